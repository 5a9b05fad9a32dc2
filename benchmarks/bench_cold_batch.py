"""The cold 1,000-vessel batch through a running ``vts serve``, and what its forecast log costs.

``POST /v1/forecasts`` of 1,000 vessels at 4 h (issue 9's bar: 100 ms cold) answered by a real
server process: uvicorn, one worker, the tree's own code and shipped model, real Redis
(127.0.0.1:6379, a private key prefix removed afterwards), the forecast log on a SQLite file,
``VTS_VERIFICATION_INTERVAL_S=0`` (the Docker Compose deployment, where ``vts verify`` scores
beside the API). The fleet is the service benchmark's (``bench_service.issue_fleet``: real
tracktable tracks, 10 h of history at 300 s, every vessel on the model path), posted through
``POST /v1/positions/batch`` first. Per tree (``--trees``: checkouts or exports of the
repository, e.g. before and after a change), in a fresh process, the trees alternating for
``--rounds`` rounds (:func:`benchmarks.alternate.alternate`), ``--repeats`` batches each of:

- **alone**: the vessels' cached forecasts deleted, then the batch once the forecast log's
  writer has written the previous batch's forecasts (``vts_forecast_log_pending`` 0);
- **back to back**: the same, without waiting for the writer (a console that asks again at
  once, or several consoles);
- **warm**: the batch again with nothing changed (every answer from the cache);

and the CPU seconds of the server process per cold batch (``/proc``, all its threads, while the
request runs). The forecast log's writer then turns the batch's 1,000 forecasts into rows and
inserts them on a thread of the same process, sharing the interpreter lock and the 2 cores with
the next requests: its CPU per forecast is measured with the tree's own
``ForecastLogWriter._write`` on the forecasts the server answered (a fresh process, a SQLite
file migrated to head, ``time.thread_time``, the median of ``--repeats`` writes of 1,000).

    .venv/bin/python benchmarks/bench_cold_batch.py --trees /tmp/before . \\
        --labels before after --out reports/bench-cold-batch
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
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
from benchmarks.bench_service import (  # noqa: E402
    FLEET_MMSI0,
    Http,
    _wait_ready,
    cache_written,
    encode_batches,
    free_port,
    issue_fleet,
    load_reports,
    long_segments,
)

REDIS_PORT = 6379
REDIS_URL = f"redis://127.0.0.1:{REDIS_PORT}/0"
VESSELS = 1000
#: Run in a process of the tree's own code: the CPU of its forecast-log writer per forecast.
WRITER_SNIPPET = """
import json, statistics, sys, time
from pathlib import Path
from service.db.forecast_log import ForecastLogWriter
from service.db.migrate import open_database
folder, repeats = Path(sys.argv[1]), int(sys.argv[2])
forecasts = json.loads((folder / "forecasts.json").read_text())
database = open_database(f"sqlite:///{folder / 'writer.sqlite3'}")
writer = ForecastLogWriter(database, retention_s=86_400)
cpu = []
for _ in range(repeats):
    writer.submit([dict(f) for f in forecasts])
    batch = list(writer._buffer)
    start = time.thread_time()
    assert writer._write(batch)
    cpu.append(time.thread_time() - start)
database.dispose()
print(json.dumps({"us_per_forecast": 1e6 * statistics.median(cpu) / len(forecasts)}))
"""
#: (figure key, what it is, unit) in the order the report lists them.
FIGURES = (
    ("alone_ms", "cold batch, the log writer idle, median wall", "ms"),
    ("back_to_back_ms", "cold batch, back to back, median wall", "ms"),
    ("warm_ms", "warm batch (all cached), median wall", "ms"),
    ("server_cpu_ms_per_cold_batch", "server CPU per cold batch (all threads)", "ms"),
    ("writer_cpu_us_per_forecast", "forecast-log writer CPU per forecast", "us"),
)


def _cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads) in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    raise KeyError(name)


def worker(tree: Path, repeats: int) -> dict[str, Any]:
    """One tree's figures (see the module docstring)."""
    import redis.asyncio as aioredis

    prefix = f"bench-cold-{uuid.uuid4().hex[:8]}"
    load_1m = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="vts-cold-") as tmp:
        port = free_port()
        env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("VTS_")},
            "VTS_REDIS_URL": REDIS_URL,
            "VTS_REDIS_KEY_PREFIX": prefix,
            "VTS_MODEL_PATH": str(tree / "models" / "cnn_ppo_actor.onnx"),
            "VTS_DATABASE_URL": f"sqlite:///{Path(tmp) / 'log.sqlite3'}",
            "VTS_LOG_LEVEL": "WARNING",
            "VTS_VERIFICATION_INTERVAL_S": "0",
            "PYTHONPATH": str(tree),
        }
        log_path = Path(tmp) / "server.log"
        argv = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1"]
        argv += ["--port", str(port)]
        with log_path.open("wb") as log:
            proc = subprocess.Popen(
                argv,
                env=env,
                cwd=tree,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        try:
            _wait_ready(port, proc, log_path, "/readyz")
            figures, forecasts = asyncio.run(_measure(port, proc.pid, prefix, repeats))
        finally:
            proc.terminate()
            proc.wait(timeout=30)

            async def clean() -> None:
                client = aioredis.Redis.from_url(REDIS_URL)
                await delete_keys(client, prefix)
                await client.aclose()

            asyncio.run(clean())
        (Path(tmp) / "forecasts.json").write_text(json.dumps(forecasts))
        done = subprocess.run(
            [sys.executable, "-c", WRITER_SNIPPET, tmp, str(repeats)],
            env={**env, "PYTHONPATH": str(tree)},
            cwd=tree,
            capture_output=True,
            text=True,
            check=False,
        )
        if done.returncode != 0:
            raise RuntimeError(f"the writer measurement failed:\n{done.stderr[-3000:]}")
        figures["writer_cpu_us_per_forecast"] = json.loads(done.stdout)["us_per_forecast"]
    return {"figures": figures, "load_average_1m": load_1m}


async def _measure(
    port: int, pid: int, prefix: str, repeats: int
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """The batch figures, and the forecasts of the last cold batch (for the writer's figure)."""
    import redis.asyncio as aioredis

    http = Http(port)
    client = aioredis.Redis.from_url(REDIS_URL)
    segments = long_segments(load_reports(), 12.0)
    preload, _ = issue_fleet(
        segments, stream_reports=0, base_s=int(time.time()) - 6 * 3600 - 36_000
    )
    for body in encode_batches(preload, 10_000):
        status, data = await http.request("POST", "/v1/positions/batch", body)
        assert status == 200, data[:300]
    mmsis = [FLEET_MMSI0 + k for k in range(VESSELS)]
    body = json.dumps({"mmsis": mmsis, "horizon_h": 4}).encode()

    async def counter(name: str) -> float:
        status, data = await http.request("GET", "/metrics")
        assert status == 200, data[:300]
        return _metric(data.decode(), name)

    async def pending() -> float:
        return await counter("vts_forecast_log_pending")

    async def writer_idle() -> None:
        deadline = time.monotonic() + 60
        while await pending() > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)

    answered: list[dict[str, Any]] = []

    async def batch(*, cold: bool) -> float:
        if cold:
            pipe = client.pipeline(transaction=False)
            for m in mmsis:
                pipe.hdel(f"{prefix}:{{{m}}}:f", "h4")
            await pipe.execute()
        misses = await counter("vts_forecast_cache_misses_total")
        start = time.perf_counter()
        status, data = await http.request("POST", "/v1/forecasts", body)
        wall = (time.perf_counter() - start) * 1000
        assert status == 200, data[:300]
        forecasts = json.loads(data)["forecasts"]
        assert {f["method"] for f in forecasts} == {"cnn-ppo"}
        computed = await counter("vts_forecast_cache_misses_total") - misses
        assert computed == (len(mmsis) if cold else 0), f"cold={cold}: {computed} computed"
        if cold:
            answered[:] = forecasts
        # The server answers before its write-back lands: the next cold batch empties the
        # cache only after it has (else that write could refill it).
        await cache_written(REDIS_PORT, mmsis, 4, prefix=prefix)
        return wall

    await batch(cold=True)  # the first call loads what is loaded lazily
    alone, cpu = [], []
    for _ in range(repeats):
        await writer_idle()
        before = _cpu_s(pid)
        alone.append(await batch(cold=True))
        cpu.append(_cpu_s(pid) - before)
    await writer_idle()
    back_to_back = [await batch(cold=True) for _ in range(repeats)]
    await writer_idle()
    warm = [await batch(cold=False) for _ in range(repeats)]
    await http.close()
    await client.aclose()
    figures = {
        "alone_ms": statistics.median(alone),
        "back_to_back_ms": statistics.median(back_to_back),
        "warm_ms": statistics.median(warm),
        "server_cpu_ms_per_cold_batch": 1000 * statistics.median(cpu),
    }
    return figures, answered


def main() -> int:
    """Measure the trees alternately and write the report."""
    parsed = tree_benchmark(
        __file__,
        __doc__.splitlines()[0],
        worker,
        default_out=ROOT / "reports" / "bench-cold-batch",
        default_repeats=10,
    )
    if parsed is None:
        return 0
    args, labels, results, loads = parsed
    runs = {label: [r["figures"] for r in rs] for label, rs in zip(labels, results, strict=True)}
    result, median = save_comparison(args, "bench_cold_batch", runs, loads)
    lines = [
        "# The cold 1,000-vessel batch through `vts serve`, and the forecast log's cost",
        "",
        f"Measured {result['measured_at']} with `{result['command']}` (what each figure is: the "
        f"program's docstring). Medians of {args.repeats} batches per run, then the median over "
        f"{args.rounds} rounds with the trees alternating, each in a fresh process and server. "
        "1-minute load average at each run's start: "
        f"{', '.join(f'{x:.1f}' for x in loads)} (2 cores). Bar (issue 9): 100 ms cold.",
        "",
    ]
    lines += figures_table(labels, median, runs, FIGURES)
    (args.out / "bench-cold-batch.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
