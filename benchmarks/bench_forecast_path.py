"""CPU of the uncached forecast path itself, before and after, alternating on a shared machine.

The service benchmark's latencies on the shared 2-core machine move by 2x from one run to the next
with the other engineers' jobs; this program measures only the computation a cache miss costs
(``service.forecast_cache._compute``: hourly histories, fine tracks, state vector, the 4-step
gated rollout with its ONNX calls, radii, JSON bodies) on the service benchmark's fleet (1,000
real tracktable tracks, 10 h of history at 300 s; ``--model``: one ONNX file for both trees),
in batches of 1, 8, 64 and 1,000 vessels, as process CPU time (``time.process_time``; ONNX
Runtime runs on one thread).

Each tree (a checkout or export of the repository: ``--trees BEFORE AFTER``) is measured in its
own fresh process, the trees alternating for ``--rounds`` rounds, so that both see the same
machine load; each figure is the median over rounds of a round's median.

    .venv/bin/python benchmarks/bench_forecast_path.py --trees /tmp/before . --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

BATCHES = (1, 8, 64, 1000)


def worker(tree: Path, n_single: int, model: Path | None) -> dict[str, Any]:
    """In a fresh process with ``tree`` first on the path: median CPU ms per batch size."""
    sys.path.insert(0, str(tree))
    import numpy as np

    import service.forecast_cache as fc
    from benchmarks.bench_service import (
        FLEET_MMSI0,
        fleet,
        load_reports,
        long_segments,
    )
    from service.predictor import OnnxPolicy
    from service.window_store import Track

    assert Path(fc.__file__).is_relative_to(tree), fc.__file__
    preload, _ = fleet(
        long_segments(load_reports(), 12.0),
        vessels=1000,
        fast=100,
        fast_every_s=10,
        slow_every_s=300,
        history_s=36_000,
        history_vessels=1000,
        stream_reports=0,
        base_s=1_700_000_000,
        mmsi0=FLEET_MMSI0,
    )
    by: dict[int, list[tuple[int, float, float]]] = {}
    for m, t, la, lo in preload:
        by.setdefault(m, []).append((t, la, lo))
    tracks = []
    for m in sorted(by):
        a = np.array(by[m], np.float64)
        nan = np.full(len(a), np.nan)
        tracks.append(Track(m, a[:, 0], a[:, 1], a[:, 2], nan, nan, nan, None, None))
    policy = OnnxPolicy(model or tree / "models" / "cnn_ppo_actor.onnx")
    out: dict[str, Any] = {
        "tree": str(tree),
        "model_version": policy.version,
        "load_average_1m": os.getloadavg()[0],
    }
    for b in BATCHES:
        n = max(7, n_single // b)
        times = []
        for k in range(n + 2):
            lo = (k * 37) % (len(tracks) - b + 1)
            start = time.process_time()
            fc._compute(tracks[lo : lo + b], policy, 4, None)
            if k >= 2:  # two warm-up calls
                times.append(time.process_time() - start)
        out[f"cpu_ms_{b}"] = 1e3 * statistics.median(times)
    return out


def main() -> int:
    """Alternate the trees, then write the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", type=Path, nargs=2, metavar=("BEFORE", "AFTER"))
    parser.add_argument("--labels", nargs=2, default=("before", "after"))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--single", type=int, default=400, help="lone forecasts per round")
    parser.add_argument("--out", type=Path, default=ROOT / "reports")
    parser.add_argument(
        "--model", type=Path, help="ONNX file both trees serve (default: each tree's own models/)"
    )
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        model = args.model.resolve() if args.model else None
        print(json.dumps(worker(args.worker.resolve(), args.single, model)))
        return 0
    sys.path.insert(0, str(ROOT))
    from benchmarks.alternate import alternate

    trees = [t.resolve() for t in args.trees]
    worker_args = ["--single", str(args.single)]
    worker_args += ["--model", str(args.model.resolve())] if args.model else []
    runs = alternate(
        Path(__file__).resolve(),
        trees,
        args.rounds,
        worker_args,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        on_run=lambda i, r: print(args.labels[i], r, flush=True),
    )
    med = [
        {b: statistics.median(r[f"cpu_ms_{b}"] for r in tree_runs) for b in BATCHES}
        for tree_runs in runs
    ]
    result = {
        "measured_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join(["python benchmarks/bench_forecast_path.py", *sys.argv[1:]]),
        "labels": list(args.labels),
        "trees": [str(t) for t in trees],
        "runs": runs,
        "median_cpu_ms": [{str(b): v for b, v in m.items()} for m in med],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench-forecast-path.json").write_text(json.dumps(result, indent=2) + "\n")
    loads = [[r["load_average_1m"] for r in tree_runs] for tree_runs in runs]
    lines = [
        "# The uncached forecast path: CPU before and after",
        "",
        f"Measured {result['measured_at']} with `{result['command']}`: process CPU of "
        "`service.forecast_cache._compute` (hourly histories, fine tracks, state vector, the "
        "4-step gated rollout with its ONNX Runtime calls, radii, JSON bodies) on the service "
        "benchmark's fleet (real tracktable tracks, 10 h of history at 300 s, "
        "`models/cnn_ppo_actor.onnx`), each tree in a fresh process, the two alternating for "
        f"{args.rounds} rounds; each figure is the median over rounds of the round's median. "
        "Model served: "
        + " / ".join(sorted({r["model_version"] for tree_runs in runs for r in tree_runs}))
        + ". "
        f"Before: {args.labels[0]}; after: {args.labels[1]}. 1-minute load average at each "
        "round's start (2 cores, shared): before "
        + ", ".join(f"{x:.1f}" for x in loads[0])
        + "; after "
        + ", ".join(f"{x:.1f}" for x in loads[1])
        + ".",
        "",
        "| vessels per call | before (ms CPU) | after (ms CPU) | after / before "
        "| after, per vessel |",
        "| --- | --- | --- | --- | --- |",
    ]
    for b in BATCHES:
        before, after = med[0][b], med[1][b]
        lines.append(
            f"| {b:,} | {before:.2f} | {after:.2f} | {after / before:.2f} | "
            f"{1e3 * after / b:.0f} us |"
        )
    lines += [
        "",
        "Per round (ms CPU, before; after):",
        "",
    ]
    for b in BATCHES:
        lines.append(
            f"- {b:,}: "
            + ", ".join(f"{r[f'cpu_ms_{b}']:.2f}" for r in runs[0])
            + "; "
            + ", ".join(f"{r[f'cpu_ms_{b}']:.2f}" for r in runs[1])
        )
    (args.out / "bench-forecast-path.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
