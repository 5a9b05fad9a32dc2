"""Redis CPU of reading windows and of ingesting into them, and the cold 1,000-vessel batch.

A forecast that is not cached reads its vessel's whole window from Redis (the forecast cache's
lookup script; ``GET /v1/vessels/{mmsi}/track`` and the replay read it through
``RedisWindowStore.windows``); every ingest call updates it. Per tree (``--trees``: checkouts or
exports of the repository, e.g. before and after a change), in a fresh process, the trees
alternating for ``--rounds`` rounds (:func:`benchmarks.alternate.alternate`):

- **fleet**: 1,000 vessels with 11 h of reports every 300 s (10 h windows of 121 fixes, the
  service benchmark's fleet shape), ingested in time order in 500-report batches of one report
  per vessel;
- **reads**: 1,000 windows read ``--repeats`` times through the forecast cache's lookup (all
  misses) and through ``windows()``: Redis's own CPU per window (the ``cmdstat_evalsha`` time of
  ``INFO commandstats``, so nothing else may use this Redis meanwhile) and this process's wall
  time for the 1,000;
- **ingest**: Redis's CPU per report for the issue load's pattern, one report per vessel per
  500-report batch, 10 s after the vessel's latest (the same 300 s slot: the usual live case)
  and 300 s after it (a new slot: the oldest fix drops out); and 10,000-report batches of 50
  reports each of 200 vessels, 10 s apart (a real day's batch: many reports per vessel per call);
- **cold batch**: ``ForecastCache.forecasts`` of the 1,000 vessels at 4 h with the tree's shipped
  model (lookup, one batched rollout, write-back; the cache emptied before each), wall ms;
- **memory**: ``MEMORY USAGE`` of each vessel's keys, mean bytes.

Real Redis on 127.0.0.1:6379, a private key prefix removed afterwards.

    .venv/bin/python benchmarks/bench_window_reads.py --trees /tmp/before . \\
        --labels before after --out reports/bench-window-reads
"""

from __future__ import annotations

import asyncio
import os
import statistics
import sys
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.alternate import (  # noqa: E402
    delete_keys,
    figures_table,
    save_comparison,
    tree_benchmark,
)

REDIS_URL = "redis://127.0.0.1:6379/0"
VESSELS = 1000
#: (figure key, what it is, unit) in the order the report lists them.
FIGURES = (
    ("lookup_redis_us_per_window", "forecast-cache lookup, Redis CPU per window", "us"),
    ("lookup_wall_ms", "forecast-cache lookup of 1,000 windows, wall", "ms"),
    ("windows_redis_us_per_window", "`windows()`, Redis CPU per window", "us"),
    ("windows_wall_ms", "`windows()` of 1,000 windows, wall", "ms"),
    ("ingest_same_slot_redis_us", "ingest 10 s after the latest fix, Redis CPU per report", "us"),
    ("ingest_new_slot_redis_us", "ingest 300 s after the latest fix, Redis CPU per report", "us"),
    ("ingest_many_redis_us", "ingest 50 reports per vessel per call, Redis CPU per report", "us"),
    ("cold_batch_ms", "cold 1,000-vessel batch (`ForecastCache.forecasts`, 4 h), wall", "ms"),
    ("bytes_per_vessel", "Redis memory per vessel (window keys, no forecast cached)", "B"),
)


def worker(tree: Path, repeats: int) -> dict[str, Any]:
    """In a fresh process with ``tree`` first on the path: the figures of :data:`FIGURES`."""
    sys.path.insert(0, str(tree))
    import service.forecast_cache as fc
    import service.window_store as ws
    from service.predictor import OnnxPolicy
    from service.report_validation import Fix

    assert Path(ws.__file__).is_relative_to(tree), ws.__file__

    async def evalsha_us(client: Any) -> float:
        stats = await client.info("commandstats")
        return float(stats.get("cmdstat_evalsha", {}).get("usec", 0.0))

    async def run() -> dict[str, Any]:
        prefix = f"vtsbench-{uuid.uuid4().hex[:8]}"
        store = ws.RedisWindowStore.from_url(REDIS_URL, prefix=prefix)
        client = store.client
        mmsis = [211_000_000 + v for v in range(VESSELS)]
        now = time.time()
        t0 = int(now) - 11 * 3600 - 600
        last: dict[int, int] = {}

        def fix(v: int, t: int) -> Any:
            # About 10 kn north-east, each vessel on its own line.
            k = t - t0
            return Fix(
                mmsi=mmsis[v],
                t_s=t,
                lat_deg=round(40.0 + 0.01 * v + 3.4e-5 * k, 7),
                lon_deg=round(-70.0 + 4.5e-5 * k, 7),
                sog_kn=10.0,
                cog_deg=45.0,
            )

        async def ingest_round(dt_s: int) -> None:
            fixes = []
            for v in range(VESSELS):
                last[v] = last.get(v, t0 - dt_s) + dt_s
                fixes.append(fix(v, last[v]))
            for lo in range(0, len(fixes), 500):
                outcomes = await store.ingest(fixes[lo : lo + 500], now_s=now)
                assert all(o.result.value == "stored" for o in outcomes), outcomes[:3]

        out: dict[str, Any] = {}
        try:
            for _ in range(11 * 12 + 1):
                await ingest_round(300)
            for key, dt in (("ingest_new_slot_redis_us", 300), ("ingest_same_slot_redis_us", 10)):
                spent = []
                for _ in range(repeats):
                    before = await evalsha_us(client)
                    await ingest_round(dt)
                    spent.append((await evalsha_us(client) - before) / VESSELS)
                out[key] = statistics.median(spent)
            spent = []
            for _ in range(repeats):
                fixes = []
                for v in range(min(200, VESSELS)):
                    fixes += [fix(v, last[v] + 10 * (j + 1)) for j in range(50)]
                    last[v] += 500
                before = await evalsha_us(client)
                outcomes = await store.ingest(fixes, now_s=now)
                spent.append((await evalsha_us(client) - before) / len(fixes))
                assert all(o.result.value == "stored" for o in outcomes), outcomes[:3]
            out["ingest_many_redis_us"] = statistics.median(spent)
            backend = fc.RedisCacheBackend(store)
            wanted = [(m, 4) for m in mmsis]
            for key, read in (
                ("lookup", lambda: backend.lookup(wanted, "bench")),
                ("windows", lambda: store.windows(mmsis)),
            ):
                cpu, wall = [], []
                for _ in range(repeats):
                    before = await evalsha_us(client)
                    start = time.perf_counter()
                    got = await read()
                    wall.append(1e3 * (time.perf_counter() - start))
                    cpu.append((await evalsha_us(client) - before) / VESSELS)
                    assert len(got) == VESSELS
                out[f"{key}_redis_us_per_window"] = statistics.median(cpu)
                out[f"{key}_wall_ms"] = statistics.median(wall)
            sizes = []
            for m in mmsis[:100]:
                keys = [k async for k in client.scan_iter(match=f"{prefix}:{{{m}}}:*")]
                sizes.append(sum([int(await client.memory_usage(k, samples=0) or 0) for k in keys]))
            out["bytes_per_vessel"] = statistics.fmean(sizes)
            policy = OnnxPolicy(tree / "models" / "cnn_ppo_actor.onnx", batch_threads=2)
            cache = fc.ForecastCache(fc.backend_for(store))
            cold = []
            for k in range(repeats + 1):
                pipe = client.pipeline(transaction=False)
                for m in mmsis:
                    pipe.hdel(store.forecast_key(m), "h4")
                await pipe.execute()
                start = time.perf_counter()
                answers = await cache.forecasts(wanted, policy=policy, in_thread=True)
                if k:  # the first warms the sessions up
                    cold.append(1e3 * (time.perf_counter() - start))
                assert all(a is not None and a.method == "cnn-ppo" for a in answers)
            out["cold_batch_ms"] = statistics.median(cold)
        finally:
            await delete_keys(client, prefix)
            await store.aclose()
        return out

    load = os.getloadavg()[0]
    return {"tree": str(tree), "load_average_1m": load, "figures": asyncio.run(run())}


def main() -> int:
    parsed = tree_benchmark(
        __file__,
        __doc__.split("\n\n")[0],
        worker,
        default_out=ROOT / "reports" / "bench-window-reads",
        default_repeats=7,
    )
    if parsed is None:
        return 0
    args, labels, results, loads = parsed
    runs = {label: [r["figures"] for r in rs] for label, rs in zip(labels, results, strict=True)}
    result, median = save_comparison(args, "bench_window_reads", runs, loads)
    command = result["command"]
    lines = [
        "# Redis CPU of window reads and ingest; the cold 1,000-vessel batch",
        "",
        f"Measured {result['measured_at']} with `{command}` (what each figure is: the program's "
        f"docstring). Medians of {args.repeats} repeats per run, then the median over "
        f"{args.rounds} rounds with the trees alternating, each in a fresh process. Redis CPU is "
        "the server's own time in `EVALSHA` calls (`INFO commandstats`). 1-minute load average at "
        f"each run's start: {', '.join(f'{x:.1f}' for x in loads)} (2 cores).",
        "",
    ]
    lines += figures_table(labels, median, runs, FIGURES)
    (args.out / "bench-window-reads.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
