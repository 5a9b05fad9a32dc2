"""What a Redis Cluster costs the window store against one plain Redis (``VTS_REDIS_CLUSTER``).

On a Cluster each multi-vessel script call keeps to one hash slot, so the ingest and forecast-cache
calls that take up to SCRIPT_VESSELS vessels on a plain Redis take one vessel each
(:meth:`service.window_store.RedisWindowStore.script_groups`). This measures what that costs, on
one machine: a private plain ``redis-server`` and a private three-node Cluster (no replicas, no
persistence; ``tests.service.stores.redis_cluster``), all on loopback, alternating for
``--rounds`` rounds, each round on fresh keys:

- **ingest**: 1,000 vessels with 11 h of reports every 300 s (10 h windows of 121 fixes, the
  service benchmark's fleet shape), one report per vessel per 500-report call, in time order:
  reports per second of wall time through ``RedisWindowStore.ingest``;
- **lookup**: the forecast cache's lookup of the 1,000 vessels (every one a miss, so every window
  is read): ms per 1,000;
- **write-back**: the forecast cache storing 1,000 computed forecasts (a 1 KB body each): ms;
- **latest fixes**: ``latest_fix_times`` of the 1,000 (what ``vts verify`` reads): ms.

The client is this process (redis-py's asyncio clients, hiredis), on the same 2 cores as every
server. Wall times, medians of ``--repeats`` per round, then the median over the rounds.

    .venv/bin/python benchmarks/bench_redis_cluster.py --out reports/bench-redis-cluster
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_service import redis_server  # noqa: E402
from service.forecast_cache import Entry, RedisCacheBackend, Served  # noqa: E402
from service.report_validation import Fix  # noqa: E402
from service.window_store import RedisWindowStore  # noqa: E402
from tests.service.stores import redis_cluster  # noqa: E402

VESSELS = 1000
SLOTS_BACK = 11 * 12 + 1
#: (figure key, what it is, unit) in the order the report lists them.
FIGURES = (
    ("ingest_reports_per_s", "ingest, one report per vessel per 500-report call", "reports/s"),
    ("lookup_ms", "forecast-cache lookup of 1,000 vessels (all misses: every window read)", "ms"),
    ("write_back_ms", "forecast-cache write-back of 1,000 forecasts", "ms"),
    ("latest_fix_times_ms", "latest fix times of 1,000 vessels (vts verify)", "ms"),
)


async def measure(url: str, *, cluster: bool, repeats: int) -> dict[str, float]:
    """One round on ``url`` under a fresh prefix (removed afterwards)."""
    prefix = f"vtsbench-{uuid.uuid4().hex[:8]}"
    store = RedisWindowStore.from_url(url, prefix=prefix, cluster=cluster)
    backend = RedisCacheBackend(store)
    mmsis = [211_000_000 + v for v in range(VESSELS)]
    now = time.time()
    t0 = int(now) - SLOTS_BACK * 300 - 600
    try:
        fixes_by_round = [
            [
                Fix(
                    mmsi=mmsis[v],
                    t_s=t0 + 300 * k,
                    lat_deg=round(40.0 + 0.01 * v + 0.01 * k, 7),
                    lon_deg=round(-70.0 + 0.013 * k, 7),
                    sog_kn=10.0,
                    cog_deg=45.0,
                )
                for v in range(VESSELS)
            ]
            for k in range(SLOTS_BACK)
        ]
        start = time.perf_counter()
        for fixes in fixes_by_round:
            for lo in range(0, len(fixes), 500):
                outcomes = await store.ingest(fixes[lo : lo + 500], now_s=now)
                assert all(o.result.accepted for o in outcomes), outcomes[:3]
        ingest_s = time.perf_counter() - start
        wanted = [(m, 4) for m in mmsis]
        lookups, puts, latest = [], [], []
        body = b"x" * 1024
        for _ in range(repeats):
            start = time.perf_counter()
            found = await backend.lookup(wanted, "bench")
            lookups.append(time.perf_counter() - start)
            assert all(f is not None and f.track is not None for f in found)
            entries = [
                Entry(m, 4, int(f.generation or 0), Served("cnn-ppo", body))
                for m, f in zip(mmsis, found, strict=True)
                if f is not None
            ]
            start = time.perf_counter()
            stored = await backend.put(entries, "bench")
            puts.append(time.perf_counter() - start)
            assert stored == VESSELS, stored
            start = time.perf_counter()
            times = await store.latest_fix_times(mmsis)
            latest.append(time.perf_counter() - start)
            assert len(times) == VESSELS
            for m in mmsis:  # the next lookup misses again
                await store.client.hdel(store.forecast_key(m), "h4")
    finally:
        keys = [k async for k in store.client.scan_iter(match=f"{prefix}:*", count=1000)]
        for key in keys:
            await store.client.delete(key)
        await store.aclose()
    return {
        "ingest_reports_per_s": VESSELS * SLOTS_BACK / ingest_s,
        "lookup_ms": 1000 * statistics.median(lookups),
        "write_back_ms": 1000 * statistics.median(puts),
        "latest_fix_times_ms": 1000 * statistics.median(latest),
    }


def main() -> int:
    """Measure both setups alternately and write the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-redis-cluster")
    args = parser.parse_args()
    runs: dict[str, list[dict[str, float]]] = {"plain Redis": [], "Redis Cluster, 3 nodes": []}
    loads: list[float] = []
    with (
        tempfile.TemporaryDirectory(prefix="vts-cluster-") as tmp,
        redis_server(Path(tmp)) as (port, _pid),
        redis_cluster(Path(tmp) / "c") as url,
    ):
        for _ in range(args.rounds):
            for label, target, cluster in (
                ("plain Redis", f"redis://127.0.0.1:{port}/0", False),
                ("Redis Cluster, 3 nodes", url, True),
            ):
                loads.append(os.getloadavg()[0])
                figures = asyncio.run(measure(target, cluster=cluster, repeats=args.repeats))
                runs[label].append(figures)
                print(label, figures, flush=True)
    median = {
        label: {k: statistics.median(r[k] for r in rs) for k, _, _ in FIGURES}
        for label, rs in runs.items()
    }
    result = {
        "measured_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": "python benchmarks/bench_redis_cluster.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}",
        "load_average_1m": loads,
        "runs": runs,
        "median": median,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench-redis-cluster.json").write_text(json.dumps(result, indent=2) + "\n")
    labels = list(runs)
    lines = [
        "# The window store on a Redis Cluster against one plain Redis",
        "",
        f"Measured {result['measured_at']} on {result['machine']} with `{result['command']}` "
        "(what each figure is: the program's docstring). Medians over "
        f"{args.rounds} rounds, the two setups alternating. 1-minute load average at each run's "
        f"start: {', '.join(f'{x:.1f}' for x in loads)}. Every server and the client share the "
        "machine's cores.",
        "",
        "| figure | " + " | ".join(labels) + " | Cluster / plain |",
        "| --- | --- | --- | --- |",
    ]
    for key, what, unit in FIGURES:
        a, b = (median[label][key] for label in labels)
        lines.append(f"| {what} | {a:,.1f} {unit} | {b:,.1f} {unit} | {b / a:.2f} |")
    lines += ["", "Per round (" + ", ".join(k for k, _, _ in FIGURES) + "):", ""]
    for label, rs in runs.items():
        lines.append(
            f"- {label}: " + "; ".join(", ".join(f"{r[k]:.1f}" for k, _, _ in FIGURES) for r in rs)
        )
    (args.out / "bench-redis-cluster.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
