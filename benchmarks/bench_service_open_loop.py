"""Single-forecast latency at a given request rate (open loop) under issue 9's ingest.

``bench_service.py`` measures issue 9's load as the issue states it: 8 closed-loop connections,
each asking again as soon as it has its answer, which keeps the server busy all the time, so its
p99 is mostly the wait behind the other connections' requests. A VTS centre's consoles ask at a
rate of their own. This program replays the same fleet (1,000 real tracks, 100 vessels
reporting every 10 s and the rest every 5 min, 2,000 reports/s streamed in 500-report batches)
and asks ``GET /v1/vessels/{mmsi}/forecast?horizon_h=4`` for random vessels at ``--rates``
requests per second, arrivals Poisson, whatever the answers' pace (``bench_service.open_loop``:
each latency runs from the request's scheduled arrival, so requests queued behind a stall are
charged for it). Per worker count (``--workers``) a fresh private Redis and ``vts serve``, the
rates in turn, ``--repeats`` runs of ``--seconds`` each; the medians over the runs.

    .venv/bin/python benchmarks/bench_service_open_loop.py --out reports/bench-service-open-loop
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_service import (  # noqa: E402
    FLEET_MMSI0,
    Meter,
    add_server_arguments,
    apply_server_arguments,
    encode_batches,
    ingest,
    issue_fleet,
    load_reports,
    long_segments,
    open_loop,
    redis_server,
    resolve_model,
    service,
)

#: (figure key, heading) of the report's table, in order.
COLUMNS = (
    ("requests_per_s", "answered/s"),
    ("p50_ms", "p50 ms"),
    ("p90_ms", "p90 ms"),
    ("p99_ms", "p99 ms"),
    ("max_ms", "max ms"),
    ("server_cpu_share", "server CPU (cores)"),
)


async def measure(args: argparse.Namespace, workdir: Path, model: Path) -> dict[str, Any]:
    """Every rate for every worker count."""
    segments = long_segments(load_reports(), 12.0)
    runs_per_workers = len(args.rates) * args.repeats + 1
    preload, stream = issue_fleet(
        segments,
        stream_reports=int(2000 * args.seconds * runs_per_workers * 1.1),
        base_s=int(time.time()) - 6 * 3600 - 36_000,
    )
    pre_bodies = encode_batches(preload, 10_000)
    feed = encode_batches(stream, 500)
    paths = [f"/v1/vessels/{FLEET_MMSI0 + k}/forecast?horizon_h=4" for k in range(1000)]
    per_run = len(feed) // runs_per_workers
    out: dict[str, Any] = {}
    for workers in args.workers:
        with (
            redis_server(workdir) as (redis_port, redis_pid),
            service(redis_port, model, workdir, workers) as (port, pid),
        ):
            await ingest(port, [pre_bodies], len(preload))
            # A warm-up run (sessions, connections, the first windows read) at the lowest rate.
            await open_loop(
                port, paths, rate=min(args.rates), seconds=args.seconds, feed=feed[:per_run]
            )
            by_rate: dict[str, list[dict[str, Any]]] = {}
            k = 1
            for _ in range(args.repeats):
                for rate in args.rates:
                    m = Meter(pid, redis_pid)
                    part = await open_loop(
                        port,
                        paths,
                        rate=rate,
                        seconds=args.seconds,
                        feed=feed[k * per_run : (k + 1) * per_run],
                        seed=k,
                    )
                    part.update(m.done())
                    part["server_cpu_share"] = part["server_cpu_s"] / part["wall_s"]
                    by_rate.setdefault(str(rate), []).append(part)
                    print(workers, rate, part, flush=True)
                    k += 1
            out[str(workers)] = by_rate
    return out


def write_report(result: dict[str, Any], out: Path) -> None:
    """The JSON and the Markdown table."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench-service-open-loop.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        "# Single-forecast latency at a request rate, under 2,000 reports/s of ingest",
        "",
        f"Measured {result['measured_at']} with `{result['command']}` ({result['wall_s']:.0f} "
        f"s; what is measured: the program's docstring). Model {result['model']}. 1-minute load "
        f"average {result['load_average_start']:.1f} at the start and "
        f"{result['load_average_end']:.1f} at the end (2 cores, shared by the service, Redis "
        "and this client). Each cell is the median over the runs; the runs' p99 are listed.",
        "",
        "| workers | requests/s asked | "
        + " | ".join(h for _, h in COLUMNS)
        + " | ingest reports/s | p99 of each run (ms) | errors |",
        "| --- | --- | " + " | ".join("---" for _ in COLUMNS) + " | --- | --- | --- |",
    ]
    for workers, by_rate in result["runs"].items():
        for rate, runs in by_rate.items():
            cells = [
                f"{statistics.median(r[key] for r in runs):.2f}"
                if key == "server_cpu_share"
                else f"{statistics.median(r[key] for r in runs):,.1f}"
                for key, _ in COLUMNS
            ]
            feed = statistics.median(r["ingest_reports_per_s"] for r in runs)
            p99s = ", ".join(f"{r['p99_ms']:.1f}" for r in runs)
            errors = sum(r["errors"] for r in runs)
            lines.append(
                f"| {workers} | {rate} | "
                + " | ".join(cells)
                + f" | {feed:,.0f} | {p99s} | {errors} |"
            )
    (out / "bench-service-open-loop.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    parser.add_argument(
        "--rates", type=lambda s: [float(x) for x in s.split(",")], default=[50, 100, 200, 400]
    )
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-service-open-loop")
    add_server_arguments(parser)
    args = parser.parse_args()
    apply_server_arguments(parser, args)
    start, load0 = time.perf_counter(), os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="vts-open-loop-") as tmp:
        workdir = Path(tmp)
        model, committed = resolve_model(workdir, args.model)
        if not committed:
            raise SystemExit("export a model first (models/cnn_ppo_actor.onnx): none found")
        runs = asyncio.run(measure(args, workdir, model))
    from service.core.model_card import ModelCard, sidecar_path

    result = {
        "measured_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": "python benchmarks/bench_service_open_loop.py " + shlex.join(sys.argv[1:]),
        "wall_s": time.perf_counter() - start,
        "model": ModelCard.load(sidecar_path(model)).version,
        "load_average_start": load0,
        "load_average_end": os.getloadavg()[0],
        "runs": runs,
    }
    write_report(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
