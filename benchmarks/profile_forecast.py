"""Where the time of one ``GET /v1/vessels/{mmsi}/forecast`` goes: cProfile of the server side.

The app runs in this process (``create_app`` with its lifespan) on the real Redis store
(127.0.0.1:6379, a private key prefix, removed afterwards) and the served model; requests are
handed to the ASGI app directly (no HTTP client, no socket), so the profile holds only the
service's own work: middleware, routing, dependencies, the store read, features, rollout, JSON.
Real tracktable reports (``US_coastal_2020_06_30.traj``) are ingested first. Profiled: 400 single
4 h forecasts of vessels with the model's full history, one at a time, twice: "uncached" (the
vessel's forecast cache is emptied before each request, outside the profile) and "cached" (asked
again with nothing changed); then ``--batches`` cold 1,000-vessel batch forecasts of the service
benchmark's fleet (:func:`profile_batch`).

    .venv/bin/python benchmarks/profile_forecast.py --out reports/profile-forecast.txt
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_service import (  # noqa: E402
    FLEET_MMSI0,
    encode_batches,
    full_history_vessels,
    issue_fleet,
    load_reports,
    long_segments,
    resolve_model,
)
from service.app import create_app  # noqa: E402
from service.config import Settings  # noqa: E402

REDIS_URL = "redis://127.0.0.1:6379/0"


async def call(app: Any, method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
    """One request through the ASGI app; (status, body)."""
    route, _, query = path.partition("?")
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": route,
        "raw_path": route.encode(),
        "query_string": query.encode(),
        "headers": [(b"host", b"127.0.0.1"), (b"content-length", str(len(body)).encode())]
        + ([(b"content-type", b"application/json")] if body else []),
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "app": app,
    }
    sent = False

    async def receive() -> dict[str, Any]:
        nonlocal sent
        if sent:
            await asyncio.sleep(3600)
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    status = 0
    chunks: list[bytes] = []

    async def send(message: dict[str, Any]) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]
        elif message["type"] == "http.response.body":
            chunks.append(message.get("body", b""))

    await app(scope, receive, send)
    return status, b"".join(chunks)


def top(profile: cProfile.Profile, n: int) -> str:
    """The ``n`` entries with the most cumulative time, then the ``n`` with the most own time."""
    buf = io.StringIO()
    stats = pstats.Stats(profile, stream=buf)
    stats.strip_dirs().sort_stats("cumulative").print_stats(n)
    stats.sort_stats("tottime").print_stats(n)
    return buf.getvalue()


async def run(args: argparse.Namespace, workdir: Path) -> str:
    """Ingest, then profile uncached and cached forecasts; the report text."""
    import redis.asyncio as aioredis

    rows = load_reports()
    head = rows[: int(len(rows) * 0.9)]
    model, _ = resolve_model(workdir)
    prefix = f"vtsprof-{uuid.uuid4().hex[:8]}"
    settings = Settings(
        redis_url=REDIS_URL,
        redis_key_prefix=prefix,
        model_path=model,
        database_url=f"sqlite:///{workdir / 'prof.sqlite3'}",
        log_level="WARNING",
    )
    app = create_app(settings)
    client = aioredis.Redis.from_url(REDIS_URL)
    out: list[str] = []
    try:
        async with app.router.lifespan_context(app):
            for body in encode_batches(head, 10_000):
                status, data = await call(app, "POST", "/v1/positions/batch", body)
                assert status == 200, data[:200]
            steps = app.state.resources.policy.feature_config.history_steps
            full = full_history_vessels(head, steps)[: args.vessels]
            paths = [f"/v1/vessels/{m}/forecast?horizon_h=4" for m in full]
            for path in paths[:20]:  # warm-up
                await call(app, "GET", path)
            for label in ("uncached", "cached"):
                profile = cProfile.Profile()
                wall: list[float] = []
                cpu: list[float] = []
                for k in range(args.requests):
                    mmsi = full[k % len(full)]
                    if label == "uncached":
                        await client.hdel(f"{prefix}:{{{mmsi}}}:f", "h4")
                    start, cpu0 = time.perf_counter(), time.process_time()
                    profile.enable()
                    status, data = await call(app, "GET", paths[k % len(paths)])
                    profile.disable()
                    wall.append(time.perf_counter() - start)
                    cpu.append(time.process_time() - cpu0)
                    assert status == 200, data[:200]
                wall.sort()
                cpu.sort()
                median_ms = 1e3 * wall[len(wall) // 2]
                cpu_ms = 1e3 * sum(cpu) / len(cpu)
                load = os.getloadavg()[0]
                out.append(
                    f"## {label}: {args.requests} requests, median {median_ms:.3f} ms wall, "
                    f"mean {cpu_ms:.3f} ms CPU of this process per request (profiler on; "
                    f"Redis's own CPU not included); load average {load:.1f}\n"
                )
                out.append(top(profile, args.top))
            if args.batches:
                out.extend(await profile_batch(app, client, prefix, args))
            settings_line = json.dumps(vars(args), default=str)
            out.insert(0, f"# One forecast request, profiled\n\n{settings_line}\n")
    finally:
        keys = [k async for k in client.scan_iter(match=f"{prefix}:*", count=1000)]
        if keys:
            await client.delete(*keys)
        await client.aclose()
    return "\n".join(out)


class Phases:
    """Wall time of the cold batch's phases, profiler off: the cache lookup (one Redis round trip
    and the windows' decoding), the computation (``_compute``, on the worker thread), the
    write-back (one round trip); the rest of the wall time is the request around them (routing,
    validation, the response body). Installed around ``backend`` and ``fc._compute`` while
    entered (each cold batch of one horizon calls each once)."""

    def __init__(self, backend: Any, fc: Any) -> None:
        self.backend, self.fc = backend, fc
        self.times: dict[str, list[float]] = {"lookup": [], "compute": [], "write-back": []}

    def __enter__(self) -> Phases:
        backend, times = self.backend, self.times
        self._saved = (backend.lookup, backend.put, self.fc._compute)
        lookup, put, compute = self._saved

        async def timed_lookup(*a: Any) -> Any:
            start = time.perf_counter()
            try:
                return await lookup(*a)
            finally:
                times["lookup"].append(time.perf_counter() - start)

        async def timed_put(*a: Any) -> Any:
            start = time.perf_counter()
            try:
                return await put(*a)
            finally:
                times["write-back"].append(time.perf_counter() - start)

        def timed_compute(*a: Any) -> Any:
            start = time.perf_counter()
            try:
                return compute(*a)
            finally:
                times["compute"].append(time.perf_counter() - start)

        backend.lookup, backend.put, self.fc._compute = timed_lookup, timed_put, timed_compute
        return self

    def __exit__(self, *exc: object) -> None:
        self.backend.lookup, self.backend.put, self.fc._compute = self._saved

    def table(self, walls_s: list[float]) -> str:
        """A markdown table of each phase's median (ms) over the batches (``walls_s``: their
        wall times, in order), and of the rest of each batch's wall time."""
        rows = ["| phase (profiler off) | median ms |", "| --- | --- |"]
        rest = list(walls_s)
        for name, values in self.times.items():
            assert len(values) == len(walls_s), (name, len(values), len(walls_s))
            rest = [r - v for r, v in zip(rest, values, strict=True)]
            rows.append(f"| {name} | {1e3 * statistics.median(values):.1f} |")
        rows.append(
            f"| the rest of the request (routing, body, response) | "
            f"{1e3 * statistics.median(rest):.1f} |"
        )
        return "\n".join(rows) + "\n"


async def profile_batch(app: Any, client: Any, prefix: str, args: argparse.Namespace) -> list[str]:
    """Cold 1,000-vessel batch forecasts (``POST /v1/forecasts``, the benchmark's fleet: real
    tracks, 10 h of history at 300 s, every vessel on the model path), the cache emptied before
    each: first back to back, then each alone (the forecast log's writer idle), with the wall
    time of its phases (:class:`Phases`). The batch is computed on a worker thread, so the
    profile is taken there (around the cache's ``_compute``) and, separately, on the event loop
    (lookup, write-back, JSON)."""
    import service.forecast_cache as fc

    segments = long_segments(load_reports(), 12.0)
    preload, _ = issue_fleet(
        segments, stream_reports=0, base_s=int(time.time()) - 6 * 3600 - 36_000
    )
    for body in encode_batches(preload, 10_000):
        status, data = await call(app, "POST", "/v1/positions/batch", body)
        assert status == 200, data[:200]
    mmsis = [FLEET_MMSI0 + k for k in range(1000)]
    body = json.dumps({"mmsis": mmsis, "horizon_h": 4}).encode()
    thread_profiles: list[cProfile.Profile] = []
    compute = fc._compute

    def profiled(*a: Any) -> Any:
        profile = cProfile.Profile()
        profile.enable()
        try:
            return compute(*a)
        finally:
            profile.disable()
            thread_profiles.append(profile)

    async def cold(
        profile: cProfile.Profile | None = None, *, alone: bool = True
    ) -> tuple[float, float]:
        pipe = client.pipeline(transaction=False)
        for m in mmsis:
            pipe.hdel(f"{prefix}:{{{m}}}:f", "h4")
        await pipe.execute()
        if alone:
            # The previous batch's forecasts go to the forecast log on the writer's thread; let
            # it finish first, so that the batch is measured alone.
            await asyncio.to_thread(app.state.operations.writer.flush, timeout_s=30.0)
        start, cpu0 = time.perf_counter(), time.process_time()
        if profile is not None:
            profile.enable()
        status, data = await call(app, "POST", "/v1/forecasts", body)
        if profile is not None:
            profile.disable()
        assert status == 200, data[:200]
        return time.perf_counter() - start, time.process_time() - cpu0

    await cold()  # warm-up
    # Back to back, as a client asking again at once meets them: the log writer's thread still
    # inserts the previous batch's forecasts while the next one is computed.
    in_a_row = sorted([1e3 * (await cold(alone=False))[0] for _ in range(args.batches)])
    phases = Phases(app.state.resources.forecast_cache.backend, fc)
    with phases:
        runs = [await cold() for _ in range(args.batches)]
    plain = sorted(runs)
    loop_profile = cProfile.Profile()
    fc._compute = profiled  # type: ignore[assignment]
    try:
        for _ in range(args.batches):
            await cold(loop_profile)
    finally:
        fc._compute = compute  # type: ignore[assignment]
    wall_ms = 1e3 * plain[len(plain) // 2][0]
    cpu_ms = 1e3 * sorted(c for _, c in plain)[len(plain) // 2]
    stats = pstats.Stats(thread_profiles[0])
    for extra in thread_profiles[1:]:
        stats.add(extra)
    buf = io.StringIO()
    stats.stream = buf  # type: ignore[attr-defined]
    stats.strip_dirs().sort_stats("cumulative").print_stats(args.top)
    stats.sort_stats("tottime").print_stats(args.top)
    return [
        f"## cold 1,000-vessel batch: {args.batches} batches, median {wall_ms:.1f} ms wall, "
        f"{cpu_ms:.1f} ms CPU of this process (profiler off for these; each batch alone, the "
        f"forecast log written before it); back to back {statistics.median(in_a_row):.1f} ms "
        f"wall; load average {os.getloadavg()[0]:.1f}\n",
        phases.table([w for w, _ in runs]),
        "### the worker thread (the rollout and the JSON bodies), profiler on\n",
        buf.getvalue(),
        "### the event loop (lookup, write-back, response), profiler on\n",
        top(loop_profile, args.top),
    ]


def main() -> int:
    """Profile and write the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=400)
    parser.add_argument("--vessels", type=int, default=100)
    parser.add_argument("--top", type=int, default=40)
    parser.add_argument(
        "--batches", type=int, default=5, help="cold 1,000-vessel batches to profile (0: none)"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "profile-forecast.txt")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="vts-prof-") as tmp:
        text = asyncio.run(run(args, Path(tmp)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
