"""Out-of-region screen of network settings: leave one tracktable file out, each setting against
the full preset, scored by the rule of :mod:`training.evaluation.input_selection`.

    python -m training.evaluation.setting_screen --data var/dataset --reference TEMPLATE \\
        --arm dropout03=dropout=0.3 --arm corr1=correction_km=1.0 [--train] \\
        [--root var/hp] [--out reports/setting-screen]

Each ``--arm NAME=FIELD=VALUE[,FIELD=VALUE]`` is one reduced-budget model per fold (seed 0,
``rotation_train train --budget reduced --gated FIELD=VALUE ...``: the full preset with those
:class:`training.model.networks.GatedConfig` fields changed; ``--arm NAME=--OPTION ...`` passes
rotation_train options instead, e.g. ``--reverse-voyages``), trained by
:mod:`training.evaluation.cross_region` in ``ROOT-NAME/`` and scored on the held-out file's judged
replay. ``--reference`` names the preset's own model per fold (``{rotation}`` in the path is the
fold), e.g. the input-selection run's model without the turn rate, which is the full preset at the
same budget and seed. Score = mean over folds and horizons of ``log(RMSE_arm / RMSE_reference)``;
a setting would be adopted only below ``-MARGIN`` (2 %), and then chosen again nested inside each
rotation as the inputs are.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from training.evaluation import cross_region
from training.evaluation.cross_region import MODEL, report_head, write_report
from training.evaluation.input_selection import FULL, MARGIN, arm_scores, choose

ROTATIONS = (
    "holdout-NYHarbor_2020_12_first_week",
    "holdout-US_coastal_2020_06_30",
    "holdout-VirginiaBeach_2020_06_04_to_06_filtered",
)


def run_arm(
    name: str,
    overrides: str,
    *,
    data: Path,
    root: Path,
    reference: str,
    train: bool,
    vts: str,
    rotations: Sequence[str] = ROTATIONS,
    base_args: str = "",
    seeds: Sequence[int] = (0,),
) -> dict[str, dict[str, list[float]]]:
    """The arm's folds: ``<file>@<seed>`` -> {``full``: the reference's RMSE, name: the arm's}.

    Seed 0's reference is ``reference`` (a model per fold); every other seed's is trained with
    ``base_args`` alone in ``ROOT-reference/`` (the same harness, the same seed as the arm's).
    """
    if overrides.startswith("--"):
        gated = overrides  # rotation_train options as given, e.g. --reverse-voyages
    else:
        gated = " ".join(f"--gated {o}" for o in overrides.split(",") if o)
    arm = _harness(
        Path(f"{root}-{name}"),
        f"--budget reduced {base_args} {gated}",
        seeds,
        data=data,
        rotations=rotations,
        train=train,
        vts=vts,
        status=f"setting screen, {name}: {overrides}",
        reference=reference,
    )
    extra = [s for s in seeds if s != 0]
    ref = (
        _harness(
            Path(f"{root}-reference"),
            f"--budget reduced {base_args}",
            extra,
            data=data,
            rotations=rotations,
            train=train,
            vts=vts,
            status="setting screen, the reference at more seeds",
        )
        if extra
        else {}
    )
    folds: dict[str, dict[str, list[float]]] = {}
    for source, rmse in arm.items():
        for seed in seeds:
            mine = rmse.get(f"{MODEL} seed {seed}")
            theirs = (
                rmse.get("preset") if seed == 0 else ref.get(source, {}).get(f"{MODEL} seed {seed}")
            )
            if mine is not None and theirs is not None:
                folds[f"{source}@{seed}"] = {FULL: theirs, name: mine}
    return folds


def _harness(
    root: Path,
    train_args: str,
    seeds: Sequence[int],
    *,
    data: Path,
    rotations: Sequence[str],
    train: bool,
    vts: str,
    status: str,
    reference: str | None = None,
) -> dict[str, dict[str, list[float]]]:
    """``cross_region`` over ``rotations`` with ``train_args`` at ``seeds``: per held-out file
    the RMSE of every method it scored."""
    argv = [
        "--data",
        str(data),
        "--root",
        str(root),
        "--out",
        str(root / "report"),
        "--seeds",
        ",".join(str(s) for s in seeds),
        "--vts",
        vts,
        "--train-args",
        " ".join(train_args.split()),
        "--rotations",
        ",".join(rotations),
        "--model-status",
        status,
    ]
    if reference is not None:
        argv += ["--model", f"preset={reference}"]
    if train:
        argv.append("--train")
    cross_region.main(argv)
    doc = json.loads((root / "report.json").read_text())
    return {r["source"]: r["rmse_km"] for r in doc["rotations"]}


def main(argv: Sequence[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--root", type=Path, default=Path("var/hp"))
    parser.add_argument("--out", type=Path, default=Path("reports/setting-screen"))
    parser.add_argument("--reference", required=True, help="the preset's model per {rotation}")
    parser.add_argument("--arm", action="append", default=[], help="NAME=FIELD=VALUE[,...]")
    parser.add_argument("--train", action="store_true")
    parser.add_argument(
        "--seeds", default="0", help="seeds per arm (and of the reference beyond seed 0)"
    )
    parser.add_argument(
        "--base-args",
        default="",
        help="rotation_train options before every arm's (what the reference was trained with, "
        "e.g. the CNN widths of an earlier preset)",
    )
    parser.add_argument(
        "--rotations",
        default=",".join(ROTATIONS),
        help="the folds (a scope's holdout rotations, e.g. of a two-file base for a nested choice)",
    )
    parser.add_argument("--conclusion", default="")
    parser.add_argument(
        "--vts",
        default=f"{sys.executable} -m training.evaluation.rotation_train",
        help=argparse.SUPPRESS,
    )
    args = parser.parse_args(argv)
    arms: dict[str, Any] = {}
    for item in args.arm:
        name, _, overrides = item.partition("=")
        folds = run_arm(
            name,
            overrides,
            data=args.data,
            root=args.root,
            reference=args.reference,
            train=args.train,
            vts=args.vts,
            rotations=[r for r in args.rotations.split(",") if r],
            base_args=args.base_args,
            seeds=[int(x) for x in args.seeds.split(",") if x != ""],
        )
        scores = arm_scores(folds, [name])
        arms[name] = {
            "overrides": overrides,
            "folds": folds,
            "score": scores.get(name),
            "adopted": choose(scores) == name,
        }
    doc = {
        **report_head("training.evaluation.setting_screen", argv),
        "margin": MARGIN,
        "arms": arms,
        "conclusion": args.conclusion,
    }
    write_report(doc, args.out, write_markdown)


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report: per arm its score, whether it is adopted, its and the reference's RMSE."""
    lines = [
        "# Out-of-region screen of network settings (leave one tracktable file out)",
        "",
        f"Command: `{doc['command']}` (code revision {doc['code_revision']}, {doc['created_at']}).",
        "",
        (__doc__ or "").split("\n\n", 2)[2].strip(),
        "",
        "| setting | score | adopted (below "
        f"-{1 - math.exp(-MARGIN):.0%}) | held-out file: RMSE km 1 / 2 / 3 / 4 h (reference) |",
        "| --- | --- | --- | --- |",
    ]
    for name, arm in doc["arms"].items():
        cells = "; ".join(
            f"{src.split('_')[0]}@{src.split('@')[-1]} {' / '.join(f'{v:.2f}' for v in per[name])} "
            f"({' / '.join(f'{v:.2f}' for v in per[FULL])})"
            for src, per in arm["folds"].items()
        )
        score = "n/a" if arm["score"] is None else f"{arm['score']:+.3f}"
        lines.append(
            f"| {name} (`{arm['overrides']}`) | {score} | "
            f"{'**yes**' if arm['adopted'] else 'no'} | {cells} |"
        )
    if doc.get("conclusion"):
        lines += ["", "## What this says", "", doc["conclusion"]]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
