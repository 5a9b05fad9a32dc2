"""Two or more trees measured alternately, each run in a fresh process of one worker script.

On a shared machine one run of each tree is not a comparison: other jobs come and go. The
micro-benchmarks that compare checkouts (``bench_forecast_path.py``, ``bench_ingest_vessels.py``)
run their own script again with ``--worker TREE`` (and their worker arguments) once per tree per
round, the trees alternating, in the tree's folder, and read the JSON the worker prints last.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


def alternate(
    script: Path,
    trees: Sequence[Path],
    rounds: int,
    worker_args: Sequence[str] = (),
    *,
    env: Mapping[str, str] | None = None,
    on_run: Callable[[int, dict[str, Any]], None] | None = None,
) -> list[list[dict[str, Any]]]:
    """Per tree, in order, the results of its ``rounds`` runs (``on_run(tree index, result)``
    after each); a worker that fails ends the program with the tail of its stderr."""
    runs: list[list[dict[str, Any]]] = [[] for _ in trees]
    for _ in range(rounds):
        for i, tree in enumerate(trees):
            cmd = [sys.executable, str(script), "--worker", str(tree), *worker_args]
            done = subprocess.run(
                cmd, env=env, cwd=tree, capture_output=True, text=True, check=False
            )
            if done.returncode != 0:
                raise SystemExit(done.stderr[-3000:])
            runs[i].append(json.loads(done.stdout.strip().splitlines()[-1]))
            if on_run is not None:
                on_run(i, runs[i][-1])
    return runs


def tree_benchmark(
    script: str,
    description: str,
    worker: Callable[[Path, int], dict[str, Any]],
    *,
    default_out: Path,
    default_repeats: int,
) -> tuple[argparse.Namespace, list[str], list[list[dict[str, Any]]], list[float]] | None:
    """The command line of a micro-benchmark that compares trees (``--trees``, ``--labels``,
    ``--rounds``, ``--repeats``, ``--out``): in a worker process (the hidden ``--worker TREE``)
    it prints ``worker(TREE, repeats)``'s JSON and returns None; else it runs :func:`alternate`
    over the trees and returns the arguments, the labels, each tree's results and the load
    averages the workers recorded (``load_average_1m``) in run order, the trees alternating.
    ``--trees`` defaults to the checkout ``script`` lies in."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--trees", type=Path, nargs="+", default=[Path(script).resolve().parents[1]]
    )
    parser.add_argument("--labels", nargs="+")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=default_repeats)
    parser.add_argument("--out", type=Path, default=default_out)
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(worker(args.worker.resolve(), args.repeats)))
        return None
    labels = args.labels or [str(t) for t in args.trees]
    if len(labels) != len(args.trees):
        parser.error("one label per tree")
    results = alternate(
        Path(script).resolve(), args.trees, args.rounds, ["--repeats", str(args.repeats)]
    )
    loads = [
        results[i][k]["load_average_1m"] for k in range(args.rounds) for i in range(len(labels))
    ]
    return args, labels, results, loads


async def delete_keys(client: Any, prefix: str) -> None:
    """Delete every Redis key under ``prefix`` (a worker's private keys), 1,000 per call."""
    keys = [k async for k in client.scan_iter(match=f"{prefix}:*", count=1000)]
    for lo in range(0, len(keys), 1000):
        await client.delete(*keys[lo : lo + 1000])


def save_comparison(
    args: argparse.Namespace,
    script: str,
    runs: dict[str, list[dict[str, float]]],
    loads: list[float],
) -> tuple[dict[str, Any], dict[str, dict[str, float]]]:
    """Per label the median over the rounds of every figure of its runs, and the report's JSON
    (``{args.out}/{script with dashes}.json``: when and how ``benchmarks/{script}.py`` measured,
    the loads, every run and the medians), written; returns the JSON object and the medians."""
    import shlex
    import statistics
    from datetime import UTC, datetime

    keys = list(next(iter(runs.values()))[0])
    median = {
        label: {k: statistics.median(r[k] for r in rs) for k in keys} for label, rs in runs.items()
    }
    result = {
        "measured_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": f"python benchmarks/{script}.py " + shlex.join(sys.argv[1:]),
        "load_average_1m": loads,
        "runs": runs,
        "median": median,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{script.replace('_', '-')}.json").write_text(json.dumps(result, indent=2) + "\n")
    return result, median


def figures_table(
    labels: Sequence[str],
    median: Mapping[str, Mapping[str, float]],
    runs: Mapping[str, Sequence[Mapping[str, float]]],
    figures: Sequence[tuple[str, str, str]],
) -> list[str]:
    """The report lines of a tree comparison whose figures are ``(key, what, unit)``: a table of
    each label's median (and the last tree's over the first's when there are two or more), then
    every run's figures per label."""
    several = len(labels) > 1
    lines = [
        "| figure | " + " | ".join(labels) + (" | last / first |" if several else " |"),
        "| --- | " + " | ".join("---" for _ in labels) + (" | --- |" if several else " |"),
    ]
    for key, what, unit in figures:
        cells = [f"{median[label][key]:,.1f} {unit}" for label in labels]
        ratio = f" | {median[labels[-1]][key] / median[labels[0]][key]:.2f} |" if several else " |"
        lines.append(f"| {what} | " + " | ".join(cells) + ratio)
    lines += ["", "Per run (" + ", ".join(key for key, _, _ in figures) + "):", ""]
    for label, rs in runs.items():
        lines.append(
            f"- {label}: "
            + "; ".join(", ".join(f"{r[key]:.1f}" for key, _, _ in figures) for r in rs)
        )
    return lines
