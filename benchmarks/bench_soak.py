"""Soak benchmark: minutes of mixed, realistic load against a real uvicorn on 127.0.0.1.

What runs:
- the service as ``python -m service.cli serve`` in a subprocess (one worker, as deployed), with
  the real Redis window store (a private key prefix, deleted afterwards) when one answers on
  127.0.0.1:6379, a fresh SQLite database (forecast log on), and an API key (``vts keys
  create``) that every request carries, so authentication is on the measured path;
- an ingest client replaying the real tracktable reports (``NYHarbor_2020_12_first_week.traj``)
  in time order through ``POST /v1/positions/batch`` at a fixed rate (the replay loops with its
  timestamps shifted forward, so time keeps moving);
- ``--clients`` closed-loop forecast clients (``GET /v1/vessels/{mmsi}/forecast``, 4 h) on
  vessels already ingested, plus a batch forecast of up to 500 vessels every 5 s and a
  forecast-log and a track query every second.

What it shows (printed, and written to ``reports/bench-soak.{md,json}``): requests and error
responses by kind (any status other than the expected 2xx counts as an error), latency
percentiles, the server's resident memory over time (first vs last fifth after warm-up, and the
slope) and the forecast log's written/dropped counters.

    .venv/bin/python benchmarks/bench_soak.py                 # 10 minutes (the default)
    .venv/bin/python benchmarks/bench_soak.py --seconds 30    # what CI runs (tests/benchmarks)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import re
import secrets
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REPLAY_FILE = "NYHarbor_2020_12_first_week.traj"


def free_port() -> int:
    """A TCP port on 127.0.0.1 nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def load_reports() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The replay file's reports sorted by time: (mmsi, t_s, lat, lon) arrays."""
    from training.data.readers import tracktable_paths
    from training.data.readers.tracktable import read_traj

    (path,) = [p for p in tracktable_paths() if p.name == REPLAY_FILE]
    df = read_traj(path).sort("t_s")
    return (
        df["mmsi"].to_numpy(),
        df["t_s"].to_numpy(),
        df["lat"].to_numpy(),
        df["lon"].to_numpy(),
    )


def rss_bytes(pid: int) -> int:
    """Resident memory of a process (Linux /proc), bytes."""
    text = Path(f"/proc/{pid}/status").read_text()
    match = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(match.group(1)) * 1024 if match else 0


def redis_answers(url: str) -> bool:
    """True when a Redis server answers PING at ``url``."""
    try:
        import redis

        return bool(redis.Redis.from_url(url, socket_timeout=1).ping())
    except Exception:
        return False


@dataclass
class Stats:
    """Latencies (s) and statuses per request kind."""

    latency_s: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    statuses: dict[str, dict[int, int]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(int))
    )
    errors: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    error_samples: list[str] = field(default_factory=list)

    def add(self, kind: str, seconds: float, status: int, ok: bool, detail: str = "") -> None:
        self.latency_s[kind].append(seconds)
        self.statuses[kind][status] += 1
        if not ok:
            self.errors[kind] += 1
            if len(self.error_samples) < 20:
                self.error_samples.append(f"{kind} {status} {detail[:200]}")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) * 1000.0 if values else float("nan")


async def _request(
    client: httpx.AsyncClient,
    stats: Stats,
    kind: str,
    method: str,
    url: str,
    *,
    ok_status: int = 200,
    **kwargs: Any,
) -> httpx.Response | None:
    t0 = time.perf_counter()
    try:
        response = await client.request(method, url, **kwargs)
    except httpx.HTTPError as exc:
        stats.add(kind, time.perf_counter() - t0, 0, False, repr(exc))
        return None
    elapsed = time.perf_counter() - t0
    ok = response.status_code == ok_status
    stats.add(kind, elapsed, response.status_code, ok, "" if ok else response.text)
    return response


async def run_load(
    base_url: str,
    api_key: str,
    *,
    duration_s: float,
    ingest_rate: float,
    clients: int,
    server_pid: int,
    seed: int,
) -> dict[str, Any]:
    """Drive the mixed load for ``duration_s``; returns the raw results."""
    mmsi, t_s, lat, lon = load_reports()
    span_s = int(t_s.max() - t_s.min()) + 2 * 3600
    stats = Stats()
    known: list[int] = []
    known_set: set[int] = set()
    ingested = {"accepted": 0, "rejected": 0}
    rng = random.Random(seed)
    memory: list[tuple[float, int]] = []
    deadline = time.monotonic() + duration_s
    started = time.monotonic()
    headers = {"X-API-Key": api_key}
    limits = httpx.Limits(max_connections=clients + 8, max_keepalive_connections=clients + 8)

    async with httpx.AsyncClient(
        base_url=base_url, headers=headers, timeout=30.0, limits=limits
    ) as client:

        async def ingest() -> None:
            batch_n = max(1, int(ingest_rate / 4))  # four batches a second
            pos, loop = 0, 0
            next_at = time.monotonic()
            while time.monotonic() < deadline:
                end = min(pos + batch_n, len(mmsi))
                shift = loop * span_s
                reports = [
                    {
                        "mmsi": int(mmsi[i]),
                        "timestamp": datetime.fromtimestamp(int(t_s[i]) + shift, UTC).strftime(
                            "%Y-%m-%dT%H:%M:%SZ"
                        ),
                        "lat": float(lat[i]),
                        "lon": float(lon[i]),
                    }
                    for i in range(pos, end)
                ]
                response = await _request(
                    client,
                    stats,
                    "ingest_batch",
                    "POST",
                    "/v1/positions/batch",
                    json={"reports": reports},
                )
                if response is not None and response.status_code == 200:
                    body = response.json()
                    rejected = {r["index"] for r in body["rejected"]}
                    ingested["accepted"] += body["accepted"]
                    ingested["rejected"] += len(rejected)
                    for k, report in enumerate(reports):
                        m = report["mmsi"]
                        if k not in rejected and m not in known_set:
                            known_set.add(m)
                            known.append(m)
                pos = end
                if pos >= len(mmsi):
                    pos, loop = 0, loop + 1
                next_at += 0.25
                await asyncio.sleep(max(0.0, next_at - time.monotonic()))

        async def forecaster() -> None:
            while time.monotonic() < deadline:
                if not known:
                    await asyncio.sleep(0.05)
                    continue
                m = rng.choice(known)
                await _request(
                    client,
                    stats,
                    "forecast_one",
                    "GET",
                    f"/v1/vessels/{m}/forecast",
                    params={"horizon_h": 4},
                )
                await asyncio.sleep(0.005)

        async def batch_forecaster() -> None:
            while time.monotonic() < deadline:
                await asyncio.sleep(5.0)
                if known:
                    chosen = rng.sample(known, min(500, len(known)))
                    await _request(
                        client,
                        stats,
                        "forecast_batch",
                        "POST",
                        "/v1/forecasts",
                        json={"mmsis": chosen, "horizon_h": 4},
                    )

        async def consoles() -> None:
            while time.monotonic() < deadline:
                await asyncio.sleep(1.0)
                if known:
                    m = rng.choice(known)
                    await _request(client, stats, "track", "GET", f"/v1/vessels/{m}/track")
                    await _request(
                        client,
                        stats,
                        "forecast_log",
                        "GET",
                        f"/v1/vessels/{m}/forecasts",
                        params={"since": "2020-01-01T00:00:00Z", "limit": 50},
                    )

        async def sampler() -> None:
            while time.monotonic() < deadline:
                memory.append((time.monotonic() - started, rss_bytes(server_pid)))
                await asyncio.sleep(2.0)

        await asyncio.gather(
            ingest(),
            batch_forecaster(),
            consoles(),
            sampler(),
            *[forecaster() for _ in range(clients)],
        )
        metrics = (await client.get("/metrics")).text
    return {
        "stats": stats,
        "memory": memory,
        "ingested": ingested,
        "vessels": len(known),
        "elapsed_s": time.monotonic() - started,
        "metrics": metrics,
    }


def _metric(text: str, name: str) -> float | None:
    match = re.search(rf"^{re.escape(name)}(?:\{{[^}}]*\}})? ([0-9.e+-]+)$", text, re.MULTILINE)
    return float(match.group(1)) if match else None


def summarise(raw: dict[str, Any], args: argparse.Namespace, store: str) -> dict[str, Any]:
    """The JSON the report is written from."""
    stats: Stats = raw["stats"]
    kinds = {}
    for kind, values in sorted(stats.latency_s.items()):
        kinds[kind] = {
            "requests": len(values),
            "errors": stats.errors.get(kind, 0),
            "statuses": {str(k): v for k, v in sorted(stats.statuses[kind].items())},
            "p50_ms": _pct(values, 50),
            "p90_ms": _pct(values, 90),
            "p99_ms": _pct(values, 99),
            "max_ms": max(values) * 1000.0,
            "rate_per_s": len(values) / raw["elapsed_s"],
        }
    memory = raw["memory"]
    warm = [(t, b) for t, b in memory if t >= raw["elapsed_s"] * 0.2] or memory
    fifth = max(1, len(warm) // 5)
    first = statistics.median(b for _, b in warm[:fifth])
    last = statistics.median(b for _, b in warm[-fifth:])
    slope = 0.0
    if len(warm) >= 3:
        ts = np.array([t for t, _ in warm])
        bs = np.array([b for _, b in warm], dtype=np.float64)
        slope = float(np.polyfit(ts, bs, 1)[0]) * 60.0 / 2**20
    metrics = raw["metrics"]
    return {
        "benchmark": "bench_soak",
        "command": "python benchmarks/bench_soak.py " + " ".join(sys.argv[1:]),
        "when": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_1m_at_end": round(os.getloadavg()[0], 2),
        },
        "setup": {
            "duration_s": round(raw["elapsed_s"], 1),
            "ingest_rate_reports_per_s": args.ingest_rate,
            "forecast_clients": args.clients,
            "store": store,
            "database": "sqlite (temporary file)",
            "replay_file": REPLAY_FILE,
            "api_key": True,
        },
        "methods_served": {
            m: _metric(metrics, f'vts_forecasts_total{{method="{m}"}}')
            for m in ("cnn-ppo", "constant-velocity", "dead-reckoning", "stay-put")
        },
        "ingested": raw["ingested"],
        "vessels_seen": raw["vessels"],
        "requests": kinds,
        "total_requests": sum(k["requests"] for k in kinds.values()),
        "error_responses": sum(k["errors"] for k in kinds.values()),
        "error_samples": stats.error_samples,
        "memory": {
            "rss_first_fifth_mib": first / 2**20,
            "rss_last_fifth_mib": last / 2**20,
            "rss_growth_mib": (last - first) / 2**20,
            "rss_slope_mib_per_min": slope,
            "rss_max_mib": max(b for _, b in memory) / 2**20,
            "samples": [[round(t, 1), round(b / 2**20, 2)] for t, b in memory],
        },
        "forecast_log": {
            "written": _metric(metrics, "vts_forecast_log_written_total"),
            "dropped": _metric(metrics, "vts_forecast_log_dropped_total"),
            "pending": _metric(metrics, "vts_forecast_log_pending"),
        },
    }


def write_report(result: dict[str, Any], out: Path) -> None:
    """``out``.json and ``out``.md."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    s, m = result["setup"], result["memory"]
    lines = [
        "# Soak benchmark",
        "",
        f"Command: `{result['command']}` ({result['when']}, Python {result['machine']['python']}, "
        f"{result['machine']['cpus']} CPUs, load average {result['machine']['loadavg_1m_at_end']} "
        "at the end: the load generator shares the CPUs with the server and with whatever else "
        "runs). Written by `benchmarks/bench_soak.py`.",
        "",
        f"{s['duration_s']} s of mixed load against one uvicorn worker on 127.0.0.1 "
        f"(store: {s['store']}; database: {s['database']}; model: {s['model']}; API key on "
        "every request): "
        f"real reports from `{s['replay_file']}` replayed in time order at "
        f"{s['ingest_rate_reports_per_s']:.0f} reports/s in batches, {s['forecast_clients']} "
        "closed-loop single-vessel forecast clients (4 h), a batch forecast of up to 500 "
        "vessels every 5 s, a track and a forecast-log query every second.",
        "",
        f"**Error responses: {result['error_responses']} of {result['total_requests']} "
        f"requests.** Reports accepted {result['ingested']['accepted']}, rejected by online "
        f"cleaning {result['ingested']['rejected']}; {result['vessels_seen']} vessels.",
        "",
        "| request | count | errors | rate /s | p50 ms | p90 ms | p99 ms | max ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for kind, k in result["requests"].items():
        lines.append(
            f"| {kind} | {k['requests']} | {k['errors']} | {k['rate_per_s']:.1f} | "
            f"{k['p50_ms']:.2f} | {k['p90_ms']:.2f} | {k['p99_ms']:.2f} | {k['max_ms']:.1f} |"
        )
    fl = result["forecast_log"]
    lines += [
        "",
        f"Server memory (RSS) after the first fifth of the run: {m['rss_first_fifth_mib']:.1f} "
        f"MiB in the first fifth, {m['rss_last_fifth_mib']:.1f} MiB in the last "
        f"(growth {m['rss_growth_mib']:+.1f} MiB, slope {m['rss_slope_mib_per_min']:+.2f} "
        f"MiB/min, max {m['rss_max_mib']:.1f} MiB).",
        "",
        f"Forecast log: {fl['written']} written, {fl['dropped']} dropped, {fl['pending']} "
        "pending at the end. Forecasts served by method: "
        + ", ".join(f"{k} {v:.0f}" for k, v in result["methods_served"].items() if v)
        + ".",
        "",
    ]
    if result["error_samples"]:
        lines += ["Error samples:", "", *[f"- `{e}`" for e in result["error_samples"]], ""]
    out.with_suffix(".md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=None, help="overrides --minutes")
    parser.add_argument("--ingest-rate", type=float, default=400.0, help="reports per second")
    parser.add_argument("--clients", type=int, default=4, help="single-forecast clients")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    parser.add_argument("--no-redis", action="store_true", help="use the in-process store")
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-soak")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    duration_s = args.seconds if args.seconds is not None else args.minutes * 60.0

    workdir = Path(tempfile.mkdtemp(prefix="vts-soak-"))
    prefix = f"vts-soak-{secrets.token_hex(4)}"
    use_redis = not args.no_redis and redis_answers(args.redis_url)
    env = {
        **os.environ,
        "VTS_DATABASE_URL": f"sqlite:///{workdir / 'vts.sqlite3'}",
        "VTS_REDIS_KEY_PREFIX": prefix,
        "VTS_LOG_LEVEL": "WARNING",
    }
    env.pop("VTS_REDIS_URL", None)
    if use_redis:
        env["VTS_REDIS_URL"] = args.redis_url
    key = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "keys",
            "create",
            "--name",
            "soak",
            "--scope",
            "ingest",
            "--scope",
            "read",
        ],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    port = free_port()
    log_path = workdir / "server.log"
    with log_path.open("w") as log_file:
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.cli",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
            ],
            env=env,
            cwd=ROOT,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    base_url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if server.poll() is not None:
                raise SystemExit(f"server exited: {log_path.read_text()[-2000:]}")
            try:
                ready = httpx.get(f"{base_url}/readyz", timeout=2).json()
                # The store and the database must be up; without a model the service still
                # serves (named fallbacks), and the report says which served.
                if ready["checks"].get("store") and ready["checks"].get("database"):
                    break
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            if time.monotonic() > deadline:
                raise SystemExit(f"server not ready in 60 s: {log_path.read_text()[-2000:]}")
            time.sleep(0.2)
        raw = asyncio.run(
            run_load(
                base_url,
                key,
                duration_s=duration_s,
                ingest_rate=args.ingest_rate,
                clients=args.clients,
                server_pid=server.pid,
                seed=args.seed,
            )
        )
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
        if use_redis:
            import redis

            r = redis.Redis.from_url(args.redis_url)
            for k in r.scan_iter(match=f"{prefix}:*", count=1000):
                r.delete(k)
    result = summarise(raw, args, "redis" if use_redis else "in-process")
    result["setup"]["model"] = ready.get("model_version") or f"none ({ready.get('model_error')})"
    write_report(result, args.out)
    m = result["memory"]
    print(
        f"soak: {result['setup']['duration_s']} s, {result['total_requests']} requests, "
        f"{result['error_responses']} error responses"
    )
    for kind, k in result["requests"].items():
        print(
            f"  {kind:<15} n={k['requests']:<7} err={k['errors']:<4} p50={k['p50_ms']:.2f} ms "
            f"p99={k['p99_ms']:.2f} ms max={k['max_ms']:.1f} ms"
        )
    print(
        f"  server RSS {m['rss_first_fifth_mib']:.1f} -> {m['rss_last_fifth_mib']:.1f} MiB "
        f"(slope {m['rss_slope_mib_per_min']:+.2f} MiB/min)"
    )
    print(f"  wrote {args.out.with_suffix('.md')} and .json")
    return 0 if result["error_responses"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
