"""Which state inputs the model reads, chosen out of region: leave-one-file-out validation, nested
inside every rotation of :mod:`training.evaluation.cross_region`.

    python -m training.evaluation.input_selection --data var/dataset --root var/sel \\
        --out reports/input-selection [--arms turn_rate,speeds,turn_rate+speeds] [--train]

An in-region validation split cannot see what an input costs in waters the model has never
sailed (the ablations in ``reports/cnn-ppo-ablations.md``: on the training regions' validation
voyages no arm beats the full model by 2 %, while out of region some inputs cost up to 2 km). So
the choice is made the way the product is judged, on files the model was not trained on:

* a **scope** is a set of source files. For each file of the scope, the harness trains on the
  scope's other files and scores on that file's judged replay (``cross_region`` on a base dataset
  cut to the scope's files, reduced budget, seed 0): the full input set and each candidate arm
  (the named state inputs held at zero in training and forecasting, ``vts train --ablate``);
* the **score** of an arm is the mean over the scope's folds and the 4 horizons of
  ``log(RMSE_arm / RMSE_full)``; the chosen set is the arm with the lowest score, if that score
  is below ``-MARGIN`` (a 2 % mean gain, about one seed's spread at this budget), else the full
  set: an input stays unless dropping it pays across the folds;
* **nested**: the rotation that holds file X out is given the choice made on the scope of the
  other files only (X is never used for it); the shipped model (trained on every file) is given
  the choice made on the scope of all files, which is its validation (its test is other waters
  through the API). The time split of the New York week trains on one file, so no
  leave-one-file-out exists inside it: it uses the shipped choice, as ``vts train`` on one's own
  waters does (the preset's inputs), and the report says that choice saw New York as a fold.

Every step resumes (the harness skips what exists). The report (``OUT.md`` / ``OUT.json``) lists
per scope and fold the RMSE of every arm, the scores and the choice.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl

#: The candidate arms (``+`` joins inputs removed together), each against the full set.
DEFAULT_ARMS = ("turn_rate", "speeds", "turn_rate+speeds", "turn_rate+speeds+straightness")
#: The mean log-RMSE gain an arm must show across a scope's folds to be chosen (2 %).
MARGIN = math.log(1.0 / 0.98)
#: What the models of the folds are (the harness's ``--train-args``).
TRAIN_ARGS = "--budget reduced --inputs all"
FULL = "full"


def scope_name(sources: Sequence[str]) -> str:
    """``scope-<file>+<file>...`` for a set of source files."""
    return "scope-" + "+".join(sorted(sources))


def write_scope_base(base: Path, sources: Sequence[str], out: Path) -> Path:
    """A base dataset in ``out`` holding only ``sources``' points and voyages (skipped if there).

    Only what :func:`training.evaluation.cross_region.write_rotation_dataset` reads from a base
    is written: the points, the voyages and the manifest (with the scope noted).
    """
    from training.data.dataset import MANIFEST, POINTS, VOYAGES

    if (out / MANIFEST).is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    keep = pl.col("source").is_in(list(sources))
    points = pl.read_parquet(base / POINTS).filter(keep)
    voyages = pl.read_parquet(base / VOYAGES).filter(keep)
    if points.get_column("source").n_unique() != len(set(sources)):
        raise SystemExit(f"input_selection: {base} lacks one of {sorted(sources)}")
    points.write_parquet(out / POINTS)
    voyages.write_parquet(out / VOYAGES)
    manifest = json.loads((base / MANIFEST).read_text())
    manifest["scope"] = {"sources": sorted(sources), "base_dataset": str(base)}
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return out


def arm_scores(folds: dict[str, dict[str, list[float]]], arms: Sequence[str]) -> dict[str, float]:
    """Mean over folds and horizons of ``log(RMSE_arm / RMSE_full)`` per arm (``folds``: fold ->
    arm (``full`` or an arm name) -> RMSE km per horizon). An arm missing from a fold is left
    out of the scores."""
    out: dict[str, float] = {}
    for arm in arms:
        logs = [
            math.log(a / f)
            for per in folds.values()
            if arm in per and FULL in per
            for a, f in zip(per[arm], per[FULL], strict=True)
        ]
        if len(logs) == 4 * len(folds):
            out[arm] = sum(logs) / len(logs)
    return out


def choose(scores: dict[str, float], margin: float = MARGIN) -> str:
    """The arm with the lowest score if below ``-margin``, else ``full``."""
    if not scores:
        return FULL
    arm = min(scores, key=lambda a: scores[a])
    return arm if scores[arm] < -margin else FULL


def run_scope(
    base: Path,
    sources: Sequence[str],
    root: Path,
    arms: Sequence[str],
    *,
    train: bool,
    vts: str,
) -> dict[str, Any]:
    """Leave-one-file-out over ``sources`` for the full set and every arm; the scope's table."""
    from training.evaluation import cross_region

    name = scope_name(sources)
    scope_root = root / name
    scope_base = write_scope_base(base, sources, scope_root / "base")
    argv = [
        "--data",
        str(scope_base),
        "--root",
        str(scope_root / "rotations"),
        "--out",
        str(scope_root / "report"),
        "--seeds",
        "0",
        "--ablations",
        ",".join(arms),
        "--rotations",
        ",".join(f"holdout-{s}" for s in sorted(sources)),
        "--train-args",
        TRAIN_ARGS,
        "--vts",
        vts,
        "--model-status",
        f"input selection, {name}: reduced budget, seed 0",
    ]
    if train:
        argv.append("--train")
    cross_region.main(argv)
    doc = json.loads((scope_root / "report.json").read_text())
    folds: dict[str, dict[str, list[float]]] = {}
    for rotation in doc["rotations"]:
        rmse = rotation["rmse_km"]
        per = {}
        if f"{cross_region.MODEL} seed 0" in rmse:
            per[FULL] = rmse[f"{cross_region.MODEL} seed 0"]
        for arm, label in rotation.get("ablations", {}).items():
            per[arm] = rmse[label]
        per["best prior"] = [min(rmse[p][h] for p in cross_region.PRIOR_NAMES) for h in range(4)]
        folds[rotation["source"]] = per
    scores = arm_scores(folds, arms)
    return {
        "scope": name,
        "sources": sorted(sources),
        "folds": folds,
        "scores": scores,
        "choice": choose(scores),
        "complete": len(scores) == len(arms),
    }


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report."""
    lines = [
        "# Which inputs the model reads: chosen by leave-one-file-out validation, nested",
        "",
        f"Command: `{doc['command']}` (code revision {doc['code_revision']}, {doc['created_at']}).",
        "",
        (__doc__ or "").split("\n\n", 2)[2].split("\n\nEvery step")[0],
        "",
        f"Arms: {', '.join(doc['arms'])} (each: those inputs held at zero); models: "
        f"`cross_region --train-args '{TRAIN_ARGS}'`, seed 0; margin "
        f"{1 - math.exp(-MARGIN):.0%} mean RMSE gain.",
        "",
        "## Choices",
        "",
        "| used by | scope (trained and validated on) | choice | best arm's score |",
        "| --- | --- | --- | --- |",
    ]
    for use, scope in doc["uses"].items():
        s = doc["scopes"][scope]
        best = min(s["scores"].values()) if s["scores"] else float("nan")
        choice = "full set" if s["choice"] == FULL else f"without {s['choice']}"
        lines.append(f"| {use} | {', '.join(s['sources'])} | **{choice}** | {best:+.3f} |")
    for scope in doc["scopes"].values():
        lines += [
            "",
            f"## {scope['scope']}",
            "",
            "Score per arm (mean log RMSE ratio to the full set over folds and horizons; "
            "negative: dropping helps): "
            + ", ".join(f"{a} {v:+.3f}" for a, v in sorted(scope["scores"].items())),
            "",
            "| validation file | arm | RMSE km 1 / 2 / 3 / 4 h | ratio to best prior |",
            "| --- | --- | --- | --- |",
        ]
        for source, per in scope["folds"].items():
            best = per["best prior"]
            for arm, values in per.items():
                if arm == "best prior":
                    continue
                cells = " / ".join(f"{v:.2f}" for v in values)
                ratio = " / ".join(f"{v / b:.2f}" for v, b in zip(values, best, strict=True))
                lines.append(f"| {source} | {arm} | {cells} | {ratio} |")
    if doc.get("conclusion"):
        lines += ["", "## What this says", "", doc["conclusion"]]
    path.write_text("\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"), help="base dataset")
    parser.add_argument("--root", type=Path, default=Path("var/sel"))
    parser.add_argument("--out", type=Path, default=Path("reports/input-selection"))
    parser.add_argument("--arms", default=",".join(DEFAULT_ARMS))
    parser.add_argument("--train", action="store_true", help="train the folds' missing models")
    parser.add_argument(
        "--scopes",
        default="",
        help="'all', 'nested' or a comma-separated list of held-out files (default: every scope)",
    )
    parser.add_argument(
        "--vts",
        default=f"{sys.executable} -m training.evaluation.rotation_train",
        help=argparse.SUPPRESS,
    )
    parser.add_argument("--conclusion", default="", help="text of the report's last section")
    args = parser.parse_args(argv)
    from training.evaluation.cross_region import (
        NEW_YORK,
        dataset_sources,
        report_head,
        write_report,
    )

    sources = dataset_sources(args.data)
    arms = [a for a in args.arms.split(",") if a]
    uses: dict[str, list[str]] = {"shipped model, time split": sources}
    for held in sources:
        uses[f"holdout-{held}"] = [s for s in sources if s != held]
    wanted = args.scopes.split(",") if args.scopes else []
    scopes: dict[str, dict[str, Any]] = {}
    for use, scope_sources in uses.items():
        if wanted and not (
            ("all" in wanted and use.startswith("shipped"))
            or ("nested" in wanted and use.startswith("holdout"))
            or use.removeprefix("holdout-") in wanted
        ):
            continue
        name = scope_name(scope_sources)
        if name not in scopes:
            scopes[name] = run_scope(
                args.data, scope_sources, args.root, arms, train=args.train, vts=args.vts
            )
    doc = {
        **report_head("training.evaluation.input_selection", argv),
        "arms": arms,
        "margin": MARGIN,
        "time_split_file": NEW_YORK,
        "uses": {u: scope_name(s) for u, s in uses.items() if scope_name(s) in scopes},
        "scopes": scopes,
        "conclusion": args.conclusion,
    }
    write_report(doc, args.out, write_markdown)


if __name__ == "__main__":
    main()
