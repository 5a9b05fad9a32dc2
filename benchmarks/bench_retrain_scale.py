"""Retraining on a season of one's own waters, at that scale: time and peak memory of the
README's commands (``vts prepare --source csv``, ``vts train --split time --init``, ``vts
export``) on a file the size of a centre's four months.

The input is real positions only: the New York harbour week of the bundled tracktable data,
``--weeks`` copies one after another in time (each shifted by a week, so the season spans
``--weeks`` weeks) and ``--fleets`` copies side by side (each its own set of MMSIs), thinned to
one report per ``--interval-s`` per vessel (a 3-minute feed by default), written as one CSV in
the MarineCadastre column layout without SOG/COG (tracktable has none). The defaults, 17 weeks x
6 fleets of the week's 140 vessels at 3-minute reports, give about 840 vessels over four months,
the order of the coast set of issue 8 (about 800 vessels, four months, 3-minute reports).

It measures time and memory, not accuracy: the weeks are copies of one another, so the test
weeks repeat the training weeks and a network that memorises tracks scores far better than it
could on a real season.

Every command runs in a fresh process through a wrapper that reports its peak resident memory
(``ru_maxrss`` of the children it waited for: the largest single process, not a sum) and wall
time; the training log's own stage times and window counts are quoted beside them. Prints and
writes ``reports/bench-retrain-scale.{json,md}``.

Usage: ``.venv/bin/python benchmarks/bench_retrain_scale.py [--weeks 17] [--fleets 6]
[--work DIR] [--out reports/bench-retrain-scale]``.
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

import polars as pl

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from training.data.readers import read_traj, tracktable_paths  # noqa: E402
from training.provenance import code_revision  # noqa: E402

WEEK_S = 7 * 86_400
VTS = [str(REPO / ".venv" / "bin" / "vts")]
#: Runs one command and prints its children's peak RSS (KiB on Linux) on the last stderr line.
_WRAP = (
    "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]).returncode; "
    "print('PEAK_RSS_KIB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
    "file=sys.stderr); sys.exit(r)"
)


def season(weeks: int, fleets: int, interval_s: int) -> pl.DataFrame:
    """The New York week repeated ``weeks`` times in time and ``fleets`` times in MMSIs, one
    report per ``interval_s`` per vessel (the first of each interval)."""
    (path,) = [p for p in tracktable_paths() if p.name.startswith("NYHarbor")]
    week = read_traj(path)
    codes = week.get_column("mmsi").rank("dense").cast(pl.Int64)
    n = int(codes.max() or 0) + 1
    week = week.with_columns(code=codes)
    parts = [
        week.with_columns(
            mmsi=pl.lit(200_000_000 + f * n) + pl.col("code"),
            t_s=pl.col("t_s") + w * WEEK_S,
        )
        for w in range(weeks)
        for f in range(fleets)
    ]
    frame = pl.concat(parts).drop("code")
    return (
        frame.with_columns(slot=pl.col("t_s") // interval_s)
        .unique(subset=["mmsi", "slot"], keep="first", maintain_order=True)
        .drop("slot")
        .sort(["mmsi", "t_s"])
    )


def write_csv(frame: pl.DataFrame, path: Path) -> None:
    """The MarineCadastre layout's first columns (MMSI, BaseDateTime, LAT, LON)."""
    frame.select(
        pl.col("mmsi").alias("MMSI"),
        pl.from_epoch("t_s", time_unit="s").dt.strftime("%Y-%m-%dT%H:%M:%S").alias("BaseDateTime"),
        pl.col("lat").alias("LAT"),
        pl.col("lon").alias("LON"),
    ).write_csv(path)


def run_stage(name: str, cmd: list[str]) -> dict[str, Any]:
    """Run ``cmd`` through the wrapper; wall time, peak RSS, exit status, stderr's tail."""
    print(f"[{name}] {shlex.join(cmd)}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", _WRAP, *cmd],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    wall = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    peak = next((int(x.split()[1]) for x in reversed(lines) if x.startswith("PEAK_RSS_KIB")), None)
    out = {
        "command": shlex.join(cmd),
        "returncode": proc.returncode,
        "wall_s": round(wall, 1),
        "peak_rss_gib": None if peak is None else round(peak / 2**20, 2),
        "stderr_tail": [x for x in lines if not x.startswith("PEAK_RSS_KIB")][-12:],
    }
    print(
        f"[{name}] {out['wall_s']} s, peak {out['peak_rss_gib']} GiB, rc {proc.returncode}",
        file=sys.stderr,
        flush=True,
    )
    if proc.returncode != 0:
        print("\n".join(out["stderr_tail"]), file=sys.stderr)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weeks", type=int, default=17)
    parser.add_argument("--fleets", type=int, default=6)
    parser.add_argument("--interval-s", type=int, default=180)
    parser.add_argument("--work", type=Path, default=Path("/tmp/vts-retrain-scale"))
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "bench-retrain-scale")
    parser.add_argument(
        "--train-args", default="", help="extra `vts train` arguments (default: none, the README's)"
    )
    parser.add_argument(
        "--evaluate-args",
        default="--neural-budget-s 60",
        help="extra `vts evaluate` arguments (default: the README's 60 s per neural baseline)",
    )
    parser.add_argument("--no-evaluate", action="store_true", help="skip `vts evaluate`")
    parser.add_argument(
        "--no-init",
        action="store_true",
        help="train from scratch instead of fine-tuning the shipped model (`--init`)",
    )
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    load_start = os.getloadavg()
    t0 = time.monotonic()
    frame = season(args.weeks, args.fleets, args.interval_s)
    csv = args.work / "season.csv"
    write_csv(frame, csv)
    made = {
        "rows": frame.height,
        "vessels": frame.get_column("mmsi").n_unique(),
        "days": round((int(frame["t_s"].max()) - int(frame["t_s"].min())) / 86_400, 1),
        "csv_gib": round(csv.stat().st_size / 2**30, 2),
        "seconds": round(time.monotonic() - t0, 1),
    }
    print(f"input: {made}", file=sys.stderr, flush=True)
    del frame
    ds, run, model = args.work / "dataset", args.work / "run", args.work / "model"
    stages = {
        "prepare": run_stage(
            "prepare",
            [
                *VTS,
                "prepare",
                "--source",
                "csv",
                "--input",
                str(csv),
                "--out",
                str(ds),
                "--columns",
                "mmsi=MMSI,timestamp=BaseDateTime,lat=LAT,lon=LON",
                "--quiet",
            ],
        )
    }
    if stages["prepare"]["returncode"] == 0:
        stages["train"] = run_stage(
            "train",
            [
                *VTS,
                "train",
                "--data",
                str(ds),
                "--out",
                str(run),
                "--split",
                "time",
                *([] if args.no_init else ["--init", str(REPO / "models" / "cnn_ppo_actor.onnx")]),
                *shlex.split(args.train_args),
            ],
        )
    if stages.get("train", {}).get("returncode") == 0:
        stages["export"] = run_stage(
            "export", [*VTS, "export", "--run", str(run), "--out", str(model)]
        )
    if stages.get("export", {}).get("returncode") == 0 and not args.no_evaluate:
        stages["evaluate"] = run_stage(
            "evaluate",
            [
                *VTS,
                "evaluate",
                "--data",
                str(ds),
                "--model",
                str(model / "cnn_ppo_actor.onnx"),
                "--run",
                str(run),
                "--out",
                str(args.work / "evaluation"),
                "--no-cache",
                *shlex.split(args.evaluate_args),
            ],
        )
    manifest = (
        json.loads((ds / "manifest.json").read_text()) if (ds / "manifest.json").exists() else {}
    )
    log_path = run / "train_log.json"
    log = json.loads(log_path.read_text()) if log_path.exists() else {}
    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "code_revision": code_revision(),
        "load_average_start": [round(x, 2) for x in load_start],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "command": shlex.join([sys.executable, *sys.argv]),
        "config": {
            "weeks": args.weeks,
            "fleets": args.fleets,
            "interval_s": args.interval_s,
            "init": not args.no_init,
        },
        "input": made,
        "dataset": {
            k: manifest.get(k)
            for k in ("vessels", "voyages", "points", "train_samples", "test_samples", "timing_s")
        },
        "dataset_bytes": sum(p.stat().st_size for p in ds.rglob("*") if p.is_file())
        if ds.exists()
        else None,
        "stages": stages,
        "evaluation": _evaluation_summary(args.work / "evaluation" / "evaluation.json"),
        "train_log": {
            k: log.get(k)
            for k in ("training_time_s", "split", "retraining_vs_shipped_generic", "kept_init")
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(render(result))
    print(render(result))
    return 0 if all(s["returncode"] == 0 for s in stages.values()) else 1


def _evaluation_summary(path: Path) -> dict[str, Any]:
    """What ``vts evaluate`` fitted the baselines on and how long each fit took."""
    if not path.exists():
        return {}
    doc = json.loads(path.read_text())
    return {
        "train_windows": doc["dataset"]["train_windows"],
        "train_windows_available": doc["dataset"].get("train_windows_available"),
        "fit_seconds": {k: m["fit_seconds"] for k, m in doc["methods"].items()},
    }


def render(r: dict[str, Any]) -> str:
    i = r["input"]
    lines = [
        "# Retraining at a season's scale: the README's commands on four months of reports",
        "",
        f"Command: `{r['command']}` (code {r['code_revision']}; {r['machine']}; load average "
        f"{r['load_average_start']} at the start, {r['load_average_end']} at the end).",
        "",
        f"Input: the New York harbour week of tracktable, {r['config']['weeks']} weeks in time x "
        f"{r['config']['fleets']} fleets of MMSIs, one report per {r['config']['interval_s']} s "
        f"per vessel: {i['rows']:,} reports, {i['vessels']:,} vessels, {i['days']} days, a "
        f"{i['csv_gib']} GiB CSV (real positions, replicated; no SOG/COG).",
        "",
        "| stage | wall s | peak RSS GiB | exit |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, s in r["stages"].items():
        lines.append(f"| `vts {name}` | {s['wall_s']} | {s['peak_rss_gib']} | {s['returncode']} |")
    lines += ["", "Commands:", ""]
    lines += [f"- {name}: `{s['command']}`" for name, s in r["stages"].items()]
    lines += [
        "",
        f"Dataset counts: {r['dataset']}; on disk {r['dataset_bytes']:,} bytes."
        if r["dataset_bytes"]
        else "",
        "",
    ]
    log = r["train_log"]
    if log.get("training_time_s") is not None:
        lines += [
            f"Training log: training_time_s {log['training_time_s']}; split "
            f"{json.dumps(log['split'])}; retraining vs the shipped generic model (test "
            f"windows) {log['retraining_vs_shipped_generic']}; kept_init {log['kept_init']}.",
            "",
        ]
    lines += [
        "**Time and memory only, not accuracy.** The season is one real week repeated, so its "
        "test weeks are copies of its training weeks: a network that memorises tracks (the "
        "evaluation's BP) scores far better here than it would on a real season, and the "
        "accuracy tables of this run's `vts evaluate` say nothing about any method. Accuracy "
        "of retraining is measured on real splits (README, Results).",
        "",
    ]
    ev = r.get("evaluation") or {}
    if ev:
        fits = ", ".join(
            f"{k} {v:.0f} s" for k, v in ev["fit_seconds"].items() if v == v and v is not None
        )
        lines += [
            f"`vts evaluate` fitted the baselines on {ev['train_windows']:,} training windows "
            f"(of {ev['train_windows_available']:,}); fit times: {fits}.",
            "",
        ]
    for name, s in r["stages"].items():
        if s["returncode"] != 0:
            lines += [
                f"`vts {name}` failed; its stderr ends:",
                "",
                "```",
                *s["stderr_tail"],
                "```",
                "",
            ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
