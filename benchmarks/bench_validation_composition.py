"""Which source files the validation voyages come from, drawn plainly and per file.

    python benchmarks/bench_validation_composition.py --root var/rot --seeds 0,3,6 \\
        --out reports/validation-composition

For every leave-one-file-out rotation that ``python -m training.evaluation.cross_region --root
ROOT`` built, the training part's windows at the full preset's start offsets, and for each seed S
the voyages ``vts train --ensemble 3 --seed S`` holds out: the common validation voyages (seed S)
and each member's own early-stopping voyages (seeds S, S+1, S+2, drawn from the rest), as
:func:`training.evaluation.scoring.split_validation` draws them, plainly (the shipped recipe) and
per source file (``Preset.stratify_validation``). Printed and written to ``OUT.{md,json}``: the
share of each draw's windows from each file, against the file's share of the training windows.
(The preset's caps on fit and validation windows subsample afterwards and are not applied here.)
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from training.commands.train import make_preset  # noqa: E402
from training.data.dataset import load_dataset, windows_at_offsets  # noqa: E402
from training.evaluation.scoring import split_validation, window_sources  # noqa: E402


def shares(labels: np.ndarray, files: list[str]) -> dict[str, float]:
    """Share of ``labels`` equal to each of ``files``."""
    return {f: float(np.mean(labels == f)) if labels.size else 0.0 for f in files}


def composition(rot_dir: Path, seeds: list[int], members: int) -> dict[str, Any]:
    """The rotation's training windows by file and every draw's shares (plain and stratified)."""
    preset = make_preset("full")
    ds = load_dataset(rot_dir / "dataset")
    train = windows_at_offsets(ds.points.filter(pl.col("split") == "train"), preset.offsets_min)
    src = window_sources(train, ds.voyages)
    files = sorted(set(src.tolist()))
    out: dict[str, Any] = {"n_windows": len(train), "train": shares(src, files), "draws": {}}
    for mode in ("plain", "stratified"):
        rows = []
        for seed in seeds:
            strata = src if mode == "stratified" else None
            fit, val = split_validation(train, preset.val_fraction, seed, strata)
            fit_src = src[fit]
            fit_w = train.subset(np.flatnonzero(fit))
            own = []
            for m in range(members):
                _, mval = split_validation(
                    fit_w, preset.val_fraction, seed + m, fit_src if strata is not None else None
                )
                own.append({"n": int(mval.sum()), "share": shares(fit_src[mval], files)})
            rows.append(
                {
                    "seed": seed,
                    "common": {"n": int(val.sum()), "share": shares(src[val], files)},
                    "members": own,
                }
            )
        out["draws"][mode] = rows
    return out


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report: one row per rotation, draw and seed."""
    lines = [
        "# Where the validation voyages come from (plain draw and per source file)",
        "",
        f"`{doc['command']}` ({doc['created_at']}). "
        + (__doc__ or "").split("\n\n", 2)[2].split("Printed")[0].strip().replace("\n", " "),
        "",
        "| rotation | file (share of the training windows) | draw | seed | common validation "
        "| members' own validation |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for rot, r in doc["rotations"].items():
        for f, share in r["train"].items():
            for mode, rows in r["draws"].items():
                for row in rows:
                    members = ", ".join(f"{100 * m['share'][f]:.0f} %" for m in row["members"])
                    lines.append(
                        f"| {rot} | {f} ({100 * share:.0f} %) | {mode} | {row['seed']} "
                        f"| {100 * row['common']['share'][f]:.0f} % | {members} |"
                    )
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT / "var" / "rot")
    parser.add_argument("--seeds", default="0,3,6")
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "validation-composition")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    rotations = sorted(
        p for p in args.root.glob("holdout-*") if (p / "dataset" / "manifest.json").is_file()
    )
    if not rotations:
        raise SystemExit(f"no leave-one-file-out rotations under {args.root}")
    doc: dict[str, Any] = {
        "command": shlex.join(
            ["python", "benchmarks/bench_validation_composition.py"]
            + (sys.argv[1:] if argv is None else argv)
        ),
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "rotations": {p.name: composition(p, seeds, args.members) for p in rotations},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    write_markdown(doc, args.out.with_suffix(".md"))
    print(args.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
