"""Does the model learn more from more data? Test RMSE of `vts train` against the number of fit
windows (``--max-fit-windows``) or fit voyages (``--max-fit-voyages``) it trains on, over seeds.

``vts train``'s full preset caps its fit windows (``training.data.dataset.MAX_FIT_WINDOWS``, drawn
at random over the fit voyages), which the bundled set (5,313) stays under but a centre's season
(hundreds of thousands of windows at the 15-minute stride) does not. This benchmark draws the curve
a cap is chosen from: for each size in ``--sizes`` and each seed in ``--seeds`` it runs ``vts train
--data D --out RUN --max-fit-windows N --seed S`` (``--by voyages``: ``--max-fit-voyages N``, the
windows of N voyages drawn at random: less data, not a thinner sample of the same), plus
``--train-args`` (e.g. ``--split time --init models/cnn_ppo_actor.onnx`` for the README's
retraining recipe), in a fresh process, and reads the run's own ``train_log.json``: the test
windows' RMSE of the exported ensemble, that RMSE over the best of constant velocity, dead
reckoning and stay-put on the same windows, the fit voyages and windows actually used and the
training time. A size of 0 means no cap.

With ``--by windows`` the windows are thinned at random, and at a 15-minute stride neighbouring
windows overlap by 9 of their 10 hours, so a thinned set keeps most of the situations of the
whole one: that curve understates what more voyages (a longer season) would buy. ``--by
voyages`` measures that directly.

Prints and writes ``<out>.json`` and ``<out>.md``.

Usage: ``.venv/bin/python benchmarks/bench_learning_curve.py [--data var/dataset] [--by
windows|voyages] [--sizes 1300,2600,0] [--seeds 1,4,7] [--train-args '...'] [--work DIR] [--out
reports/learning-curve]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from training.provenance import code_revision  # noqa: E402

VTS = [str(REPO / ".venv" / "bin" / "vts")]
#: ``--max-fit-windows`` / ``--max-fit-voyages`` for "no cap": larger than any prepared set.
NO_CAP = 10**9
#: What ``--by`` caps: the ``vts train`` option.
CAP_OPTION = {"windows": "--max-fit-windows", "voyages": "--max-fit-voyages"}
HORIZONS_H = (1, 2, 3, 4)


def train_once(
    data: Path, run: Path, size: int, seed: int, extra: list[str], by: str = "windows"
) -> dict[str, Any]:
    """One ``vts train`` with ``size`` fit windows or voyages (``by``; 0: all); the figures of its
    log (or the failure's tail)."""
    cmd = [
        *VTS,
        "train",
        "--data",
        str(data),
        "--out",
        str(run),
        "--seed",
        str(seed),
        CAP_OPTION[by],
        str(size or NO_CAP),
        *extra,
    ]
    print(f"[size {size or 'all'} seed {seed}] {shlex.join(cmd)}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-12:]
        print("\n".join(tail), file=sys.stderr)
        return {"size": size, "seed": seed, "returncode": proc.returncode, "stderr_tail": tail}
    log = json.loads((run / "train_log.json").read_text())
    test = log["test"]
    out = {
        "size": size,
        "seed": seed,
        "returncode": 0,
        "wall_s": round(wall, 1),
        "training_time_s": round(float(log["training_time_s"]["total"]), 1),
        "fit_windows": [m["n_fit_windows"] for m in log["dataset"].get("members", [])]
        or [log["dataset"]["n_fit_windows"]],
        "fit_voyages": log["split"]["caps"]["fit_voyages"]["after"],
        "test_windows": log["dataset"]["n_test_windows"],
        "rmse_km": [round(float(x), 4) for x in test["cnn_ppo"]["rmse_km"]],
        "ratio": [round(float(x), 4) for x in test["cnn_ppo_over_best_baseline"]],
    }
    print(
        f"[size {size or 'all'} seed {seed}] {out['wall_s']} s, fit {out['fit_windows']}, "
        f"ratio {out['ratio']}",
        file=sys.stderr,
        flush=True,
    )
    return out


def summarise(runs: list[dict[str, Any]], sizes: list[int]) -> list[dict[str, Any]]:
    """Per size: mean and spread over seeds of the RMSE and the ratio, mean fit windows, time."""
    rows = []
    for size in sizes:
        ok = [r for r in runs if r["size"] == size and r["returncode"] == 0]
        if not ok:
            rows.append({"size": size, "seeds": 0})
            continue
        rmse = np.array([r["rmse_km"] for r in ok])
        ratio = np.array([r["ratio"] for r in ok])
        rows.append(
            {
                "size": size,
                "seeds": len(ok),
                "fit_windows_mean": round(float(np.mean([np.mean(r["fit_windows"]) for r in ok]))),
                "fit_voyages_mean": round(float(np.mean([r.get("fit_voyages", 0) for r in ok]))),
                "rmse_km_mean": np.round(rmse.mean(axis=0), 3).tolist(),
                "rmse_km_sd": np.round(
                    rmse.std(axis=0, ddof=1) if len(ok) > 1 else 0 * rmse[0], 3
                ).tolist(),
                "ratio_mean": np.round(ratio.mean(axis=0), 3).tolist(),
                "training_time_s_mean": round(
                    float(np.mean([r["training_time_s"] for r in ok])), 1
                ),
            }
        )
    return rows


def render(r: dict[str, Any]) -> str:
    """The report's markdown."""
    lines = [
        f"# Learning curve: test RMSE against the number of fit {r['by']}",
        "",
        f"`{r['command']}`",
        "",
        f"Code {r['code_revision']}; {r['machine']}; load average at start "
        f"{r['load_average_start']}, at end {r['load_average_end']}. Training arguments: "
        f"`{r['train_args'] or '(the full preset)'}`; {r['test_windows']} test windows.",
        "",
        "Mean over seeds "
        + ", ".join(map(str, r["seeds"]))
        + " (sd in brackets). The ratio is the "
        "ensemble's RMSE over the best of constant velocity, dead reckoning and stay-put on the "
        "same test windows, per horizon.",
        "",
        f"| `{CAP_OPTION[r['by']]}` | fit voyages | fit windows per member "
        "| RMSE km 1 / 2 / 3 / 4 h | ratio 1 / 2 / 3 / 4 h | training s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in r["summary"]:
        if not row["seeds"]:
            lines.append(f"| {row['size'] or 'all'} | failed | | | | |")
            continue
        rmse = " / ".join(
            f"{m:.2f} ({s:.2f})"
            for m, s in zip(row["rmse_km_mean"], row["rmse_km_sd"], strict=True)
        )
        ratio = " / ".join(f"{x:.3f}" for x in row["ratio_mean"])
        lines.append(
            f"| {row['size'] or 'all'} | {row['fit_voyages_mean']} | {row['fit_windows_mean']:,} "
            f"| {rmse} | {ratio} | "
            f"{row['training_time_s_mean']} |"
        )
    lines += [
        "",
        "The windows are thinned at random; neighbouring windows at the 15-minute stride share 9 "
        "of their 10 hours, so a thinned set keeps most situations of the whole one and the curve "
        "understates what more voyages would buy."
        if r["by"] == "windows"
        else "Each run trains on the windows of that many fit voyages, drawn at random (less "
        "data, not a thinner sample of the same); the members' own early-stopping voyages come "
        "out of them.",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO / "var" / "dataset")
    parser.add_argument(
        "--by", choices=sorted(CAP_OPTION), default="windows", help="what --sizes caps"
    )
    parser.add_argument("--sizes", default="1300,2600,0", help="the caps; 0 = no cap")
    parser.add_argument("--seeds", default="1,4,7", help="`vts train --seed` of each run")
    parser.add_argument("--train-args", default="", help="extra `vts train` arguments")
    parser.add_argument("--work", type=Path, default=Path("/tmp/vts-learning-curve"))
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "learning-curve")
    args = parser.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    extra = shlex.split(args.train_args)
    load_start = os.getloadavg()
    runs = [
        train_once(args.data, args.work / f"n{size}-s{seed}", size, seed, extra, args.by)
        for size in sizes
        for seed in seeds
    ]
    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "code_revision": code_revision(),
        "command": shlex.join([sys.executable, *sys.argv]),
        "load_average_start": [round(x, 2) for x in load_start],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "data": str(args.data),
        "by": args.by,
        "train_args": args.train_args,
        "seeds": seeds,
        "test_windows": next((r["test_windows"] for r in runs if r["returncode"] == 0), None),
        "runs": runs,
        "summary": summarise(runs, sizes),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(render(result))
    print(render(result))
    return 0 if all(r["returncode"] == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
