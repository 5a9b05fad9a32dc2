"""The prepared dataset's counts beside the paper's: ``reports/dataset.{md,json}``.

Usage: ``.venv/bin/python -m training.data.dataset_report --data var/dataset --out
reports/dataset``.
Reads the dataset written by ``vts prepare`` (never recomputes it), prints the comparison and
writes it. The paper's figures are its NOAA 2024 cargo dataset (DESIGN.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Final

import numpy as np
import polars as pl

from training.data.dataset import Dataset, load_dataset, make_windows

#: The CNN-PPO paper's dataset (NOAA 2024, cargo ships).
PAPER: Final = {
    "vessels": 154,
    "voyages": 260,
    "points": 321_000,
    "train_samples": 6_424,
    "test_samples": 1_636,
}


def summarise(ds: Dataset) -> dict[str, Any]:
    """Counts, per-source breakdown, voyage durations and window counts at other grid offsets."""
    m = ds.manifest
    voyages = ds.voyages
    hours = (voyages.get_column("n_points").to_numpy() - 1) / 60.0
    per_source = (
        voyages.group_by("source", maintain_order=True)
        .agg(
            pl.len().alias("voyages"),
            pl.col("mmsi").n_unique().alias("vessels"),
            pl.col("n_points").sum().alias("points"),
            (pl.col("split") == "test").sum().alias("test_voyages"),
        )
        .to_dicts()
    )
    train_pts = ds.points.filter(pl.col("split") == "train")
    test_pts = ds.points.filter(pl.col("split") == "test")
    stride: dict[str, dict[str, int]] = {}
    for minutes in (60, 30, 20, 15, 5):
        offsets = range(0, 60, minutes)
        stride[f"{minutes}_min"] = {
            "train_samples": sum(len(make_windows(train_pts, offset_min=o)) for o in offsets),
            "test_samples": sum(len(make_windows(test_pts, offset_min=o)) for o in offsets),
        }
    ours = {key: int(m[key]) for key in PAPER}
    return {
        "dataset": str(ds.root),
        "content_hash": m["content_hash"],
        "code_revision": m.get("code_revision"),
        "ours": ours,
        "paper": PAPER,
        "ratio": {key: round(ours[key] / PAPER[key], 3) for key in PAPER},
        "train_voyages": m["train_voyages"],
        "test_voyages": m["test_voyages"],
        "rows_read": m["rows_read"],
        "rows_kept": m["rows_kept"],
        "voyages_segmented": m["voyages_segmented"],
        "voyages_too_short": m["voyages_too_short"],
        "drops": m["drops"],
        "per_source": per_source,
        "voyage_hours": {
            "mean": round(float(hours.mean()), 2),
            "median": round(float(np.median(hours)), 2),
            "min": round(float(hours.min()), 2),
            "max": round(float(hours.max()), 2),
        },
        "points_per_voyage": {
            "ours": round(m["points"] / max(m["voyages"], 1)),
            "paper": round(PAPER["points"] / PAPER["voyages"]),
        },
        "samples_by_window_stride": stride,
        "configuration": m["configuration"],
    }


def render(s: dict[str, Any], command: str) -> str:
    """Markdown of a summary."""
    ours, paper = s["ours"], s["paper"]
    names = {
        "vessels": "vessels",
        "voyages": "voyages (>= 12 h)",
        "points": "points (per-minute)",
        "train_samples": "train samples",
        "test_samples": "test samples",
    }
    lines = [
        "# Training dataset: tracktable (bundled) beside the paper's NOAA 2024 cargo set",
        "",
        f"Produced by `vts prepare --source tracktable --out var/dataset`, then `{command}`.",
        f"Content hash `{s['content_hash']}`, code revision `{s['code_revision']}`.",
        "",
        "| count | ours | paper | ours / paper |",
        "| --- | ---: | ---: | ---: |",
    ]
    for key, label in names.items():
        approx = "about " if key == "points" else ""
        lines.append(
            f"| {label} | {ours[key]:,} | {approx}{paper[key]:,} | {s['ratio'][key]:.2f} |"
        )
    vh = s["voyage_hours"]
    ppv = s["points_per_voyage"]
    lines += [
        "",
        f"Split: {s['train_voyages']} train / {s['test_voyages']} test voyages (8:2 by voyage, "
        f"seed {s['configuration']['seed']}; no voyage in both). Windows: 11 hourly points "
        "(10 displacements) of history and up to 4 future hours, stride 1 h, never across a "
        "voyage boundary.",
        "",
        f"Voyage length: mean {vh['mean']} h, median {vh['median']} h, range {vh['min']}-"
        f"{vh['max']} h; {ppv['ours']} points per voyage against the paper's {ppv['paper']} "
        "(321,000 / 260), so the voyages are of the same length.",
        "",
        "## Why the counts differ",
        "",
        "- Different data. The bundled tracktable files are one day of all US coasts, a week of "
        "New York harbour and three days of Virginia Beach (coastal and harbour traffic, ferries, "
        "long stops); the paper used NOAA 2024 cargo ships. The files carry no vessel type, so "
        "the cargo filter (types 70-79) does not apply; every vessel with a >= 12 h continuous "
        "track counts.",
        "- Samples per voyage. With an hourly stride a voyage of H hourly points gives H - 11 "
        "windows; our ~20 h voyages give ~9 each. The paper's 8,060 samples from 260 voyages "
        "(31 per voyage) are more than an hourly stride of voyages this long can give, so the "
        "paper's windows overlap more densely. The same points on a finer grid of window starts "
        "(`make_windows(points, offset_min=o)` for each offset o); `vts train` (full preset) "
        "trains on the 15-minute stride (issue 8 item 3), validation voyages carved out of the "
        "train voyages, the test split kept at 1 h as judged:",
        "",
        "| window stride | train samples | test samples |",
        "| --- | ---: | ---: |",
    ]
    for key, value in s["samples_by_window_stride"].items():
        lines.append(
            f"| {key.replace('_', ' ')} | {value['train_samples']:,} | {value['test_samples']:,} |"
        )
    lines += [
        "",
        "## Per source file",
        "",
        "| source | vessels | voyages | test voyages | points |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for row in s["per_source"]:
        lines.append(
            f"| {row['source']} | {row['vessels']} | {row['voyages']} | {row['test_voyages']} | "
            f"{row['points']:,} |"
        )
    lines += [
        "",
        "## Cleaning",
        "",
        f"{s['rows_read']:,} raw reports read, {s['rows_kept']:,} kept; "
        f"{s['voyages_segmented']:,} voyages after splitting at gaps > 1 h, of which "
        f"{s['voyages_too_short']:,} were shorter than 12 h.",
        "",
        "| drop reason | reports |",
        "| --- | ---: |",
    ]
    for reason, count in s["drops"].items():
        lines.append(f"| {reason} | {count:,} |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print and write the dataset report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=Path("reports/dataset"))
    args = parser.parse_args(argv)
    summary = summarise(load_dataset(args.data))
    command = f"python -m training.data.dataset_report --data {args.data} --out {args.out}"
    text = render(summary, command)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text, encoding="utf-8")
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
