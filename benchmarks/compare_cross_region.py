"""Two designs of the CNN-PPO side by side on the same rotations: per rotation the mean over seeds
of each design's RMSE, its ratio to the best prior, and the relative change, plus (optionally) the
same for two folders of ``bench_judged_model.py`` runs of the rotation models (e.g. at 12-minute
reports).

    python benchmarks/compare_cross_region.py \
        --before reports/angle-turn/cnn-ppo-cross-region.json \
        --after reports/cnn-ppo-cross-region.json \
        --judged-before reports/angle-turn/judged-holdout-cadence-720 \
        --judged-after reports/judged-holdout-cadence-720 --out reports/cross-track-turn

``--before`` / ``--after`` take ``training.evaluation.cross_region`` documents (comma-separated
lists are merged, e.g. one per group of seeds); only the seeds both designs have are compared.
The judged folders hold ``<FILE>-s<S>.json`` files (``FILE`` the held-out tracktable file).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

SEED_KEY = re.compile(r"^CNN-PPO seed (\d+)$")
JUDGED_FILE = re.compile(r"^(?P<file>.+)-s(?P<seed>\d+)\.json$")


def load_cross_region(paths: list[Path]) -> dict[str, dict[str, Any]]:
    """rotation -> {"seeds": {seed: rmse[4]}, "best": rmse[4], "gate": rmse[4], "n": samples};
    ``gate`` is the prior gate's mean over its seeds where the document fitted it at several
    (``prior_gate``), else its one row."""
    out: dict[str, dict[str, Any]] = {}
    for path in paths:
        for rot in json.loads(path.read_text())["rotations"]:
            entry = out.setdefault(rot["rotation"], {"seeds": {}})
            entry["best"] = np.asarray(rot["best_prior_km"], float)
            gate = rot.get("prior_gate", {}).get("rmse_km_mean")
            if gate is None:  # a document from before the gate was fitted at several seeds
                gate = rot["rmse_km"]["prior gate"]
            entry["gate"] = np.asarray(gate, float)
            entry["n"] = int(rot["n_samples"])
            for key, rmse in rot["rmse_km"].items():
                m = SEED_KEY.match(key)
                if m:
                    entry["seeds"][int(m.group(1))] = np.asarray(rmse, float)
    return out


def load_judged(folder: Path) -> dict[str, dict[int, dict[str, Any]]]:
    """held-out file -> seed -> the run's document (files named ``<FILE>-s<S>.json``)."""
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for path in sorted(folder.glob("*.json")):
        m = JUDGED_FILE.match(path.name)
        if m:
            out.setdefault(m.group("file"), {})[int(m.group("seed"))] = json.loads(path.read_text())
    return out


def _command_args(argv: list[str]) -> str:
    """The command line as a shell would take it, the ``--intro`` text (the report's opening,
    printed above it) shown as ``TEXT``."""
    out: list[str] = []
    for i, arg in enumerate(argv):
        out.append("TEXT" if i > 0 and argv[i - 1] == "--intro" else shlex.quote(arg))
    return " ".join(out)


def fmt(values: Any, digits: int = 2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values)


def pct(values: Any) -> str:
    return " / ".join(f"{100 * v:+.1f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--before", required=True, help="cross_region JSON(s), comma-separated")
    parser.add_argument("--after", required=True, help="cross_region JSON(s), comma-separated")
    parser.add_argument("--before-label", default="before")
    parser.add_argument("--after-label", default="after")
    parser.add_argument("--judged-before", type=Path, default=None)
    parser.add_argument("--judged-after", type=Path, default=None)
    parser.add_argument("--judged-label", default="judged replay runs")
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.json")
    parser.add_argument("--title", default="Two designs on the same rotations")
    parser.add_argument("--intro", default="", help="text between the title and the tables")
    args = parser.parse_args()
    before = load_cross_region([Path(p) for p in args.before.split(",")])
    after = load_cross_region([Path(p) for p in args.after.split(",")])
    rows: list[dict[str, Any]] = []
    for rotation, b in before.items():
        a = after.get(rotation)
        if a is None:
            continue
        seeds = sorted(set(b["seeds"]) & set(a["seeds"]))
        if not seeds:
            continue
        mb = np.mean([b["seeds"][s] for s in seeds], axis=0)
        ma = np.mean([a["seeds"][s] for s in seeds], axis=0)
        rows.append(
            {
                "rotation": rotation,
                "samples": a["n"],
                "seeds": seeds,
                "before_rmse_km": mb.tolist(),
                "after_rmse_km": ma.tolist(),
                "before_ratio": (mb / b["best"]).tolist(),
                "after_ratio": (ma / a["best"]).tolist(),
                "prior_gate_ratio": (a["gate"] / a["best"]).tolist(),
                "relative_change": (ma / mb - 1.0).tolist(),
                "before_ratio_by_seed": {s: (b["seeds"][s] / b["best"]).tolist() for s in seeds},
                "after_ratio_by_seed": {s: (a["seeds"][s] / a["best"]).tolist() for s in seeds},
            }
        )
    judged: list[dict[str, Any]] = []
    if args.judged_before is not None and args.judged_after is not None:
        jb, ja = load_judged(args.judged_before), load_judged(args.judged_after)
        for held_out, runs_b in jb.items():
            runs_a = ja.get(held_out, {})
            seeds = sorted(set(runs_b) & set(runs_a))
            if not seeds:
                continue

            def mean_of(runs: dict[int, dict[str, Any]], key: str, s: list[int] = seeds) -> Any:
                if key == "ratio":
                    return np.mean([runs[i]["ratio_to_best_baseline"] for i in s], axis=0)
                return np.mean([runs[i]["rmse_km"]["cnn_ppo (API)"] for i in s], axis=0)

            rb, ra = mean_of(runs_b, "rmse"), mean_of(runs_a, "rmse")
            judged.append(
                {
                    "held_out": held_out,
                    "seeds": seeds,
                    "samples": int(runs_a[seeds[0]]["samples"]),
                    "before_ratio": mean_of(runs_b, "ratio").tolist(),
                    "after_ratio": mean_of(runs_a, "ratio").tolist(),
                    "relative_change": (ra / rb - 1.0).tolist(),
                    "before_ratio_by_seed": {s: runs_b[s]["ratio_to_best_baseline"] for s in seeds},
                    "after_ratio_by_seed": {s: runs_a[s]["ratio_to_best_baseline"] for s in seeds},
                }
            )
    mean_change = float(np.mean([r["relative_change"] for r in rows])) if rows else float("nan")
    doc = {
        "command": "python benchmarks/compare_cross_region.py " + _command_args(sys.argv[1:]),
        "before": args.before,
        "after": args.after,
        "rotations": rows,
        "mean_relative_change": mean_change,
        "judged": judged,
        "intro": args.intro,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# {args.title}", ""]
    if args.intro:
        lines += [args.intro, ""]
    lines += [
        f"`{doc['command']}`",
        "",
        f"RMSE of each design, mean over the seeds both have; ratio to the best prior at 1 / 2 / 3 "
        f"/ 4 h; change = {args.after_label} / {args.before_label} - 1 of that mean RMSE "
        "(negative: better).",
        "",
        f"| rotation | samples | seeds | {args.before_label} ratio | {args.after_label} ratio "
        "| change % | prior gate ratio |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['rotation']} | {r['samples']} | {', '.join(map(str, r['seeds']))} "
            f"| {fmt(r['before_ratio'])} | {fmt(r['after_ratio'])} | {pct(r['relative_change'])} "
            f"| {fmt(r['prior_gate_ratio'])} |"
        )
    lines += ["", f"Mean change over rotations and horizons: {100 * mean_change:+.2f} %.", ""]
    lines += ["Per seed, ratio to the best prior:", ""]
    for r in rows:
        for s in r["seeds"]:
            lines.append(
                f"- {r['rotation']} seed {s}: {fmt(r['before_ratio_by_seed'][s])} -> "
                f"{fmt(r['after_ratio_by_seed'][s])}"
            )
    if judged:
        lines += [
            "",
            f"{args.judged_label} (`benchmarks/bench_judged_model.py`, mean over seeds):",
            "",
            f"| held out | samples | seeds | {args.before_label} ratio | {args.after_label} ratio "
            "| change % | per seed, ratio at 1 h |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for j in judged:
            b1, a1 = j["before_ratio_by_seed"], j["after_ratio_by_seed"]
            per_seed = ", ".join(f"s{s} {b1[s][0]:.2f} -> {a1[s][0]:.2f}" for s in j["seeds"])
            lines.append(
                f"| {j['held_out']} | {j['samples']} | {', '.join(map(str, j['seeds']))} "
                f"| {fmt(j['before_ratio'])} | {fmt(j['after_ratio'])} "
                f"| {pct(j['relative_change'])} | {per_seed} |"
            )
    lines.append("")
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
