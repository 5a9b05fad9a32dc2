"""``vts verify`` run as operators run it (a subprocess) beside an API that does not verify.

Real reports (the busiest Virginia Beach vessel of the tracktable file) go through an app started
with ``VTS_VERIFICATION_INTERVAL_S=0`` on real Redis and a SQLite file: a forecast is asked,
then the later reports make its points due. Nothing is scored until ``vts verify`` runs on the
same Redis prefix and database; then ``GET /v1/verification`` reports the points it scored and
its ``--metrics-port`` counts them. The worker's scoring equals the offline replay's
(``test_verification_replay.py``, the ``vts verify`` case); here the command itself: its
wiring, its refusals and its clean stop on SIGTERM.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.config import PROJECT_ROOT
from service.db.migrate import open_database
from service.db.repository import list_models
from service.report_validation import format_timestamp
from tests.service.db.conftest import pg_url  # noqa: F401  (the fixture)
from tests.service.stores import REDIS_URL, delete_cluster_prefix, delete_prefix, test_prefix
from tests.service.test_cli_serve import _free_port
from tests.service.test_verification_replay import _vessels


@pytest.fixture()
def prefix() -> Iterator[str]:
    name = test_prefix()
    yield name
    asyncio.run(delete_prefix(REDIS_URL, name))


def _env(**settings: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VTS_")}
    env.update(settings)
    return env


def _verify(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "verify", *args],
        env=env,
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_verify_without_redis_is_refused(tmp_path: Path) -> None:
    done = _verify([], _env(VTS_DATABASE_URL=f"sqlite:///{tmp_path / 'vts.sqlite3'}"))
    assert done.returncode == 2
    assert "VTS_REDIS_URL is not set" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "vts.sqlite3").exists()  # refused before touching anything


@pytest.mark.parametrize("interval", ["0", "-1", "nan"])
def test_verify_refuses_an_interval_that_is_not_positive(tmp_path: Path, interval: str) -> None:
    env = _env(VTS_REDIS_URL=REDIS_URL, VTS_DATABASE_URL=f"sqlite:///{tmp_path / 'v.sqlite3'}")
    done = _verify(["--interval-s", interval], env)
    assert done.returncode == 2
    assert "--interval-s must be > 0" in done.stderr and "Traceback" not in done.stderr


def test_verify_with_a_database_it_cannot_reach_says_so(tmp_path: Path) -> None:
    env = _env(
        VTS_REDIS_URL=REDIS_URL,
        VTS_DATABASE_URL="postgresql+psycopg://nobody@127.0.0.1:1/none",
    )
    done = _verify(["--interval-s", "0.2"], env)
    assert done.returncode == 2
    assert done.stderr.startswith("vts verify: cannot reach the database"), done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.redis
@pytest.mark.parametrize(
    "backend",
    ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres), "sqlite, Redis Cluster"],
)
def test_vts_verify_scores_what_an_api_that_does_not_verify_logged(
    make_client: Callable[..., TestClient],
    serving_model_path: Path,
    tmp_path: Path,
    prefix: str,
    backend: str,
    request: pytest.FixtureRequest,
) -> None:
    """On SQLite, on PostgreSQL as ``docker-compose.yml`` runs it, and on a Redis Cluster."""
    database = (
        str(request.getfixturevalue("pg_url"))
        if backend == "postgresql"
        else f"sqlite:///{tmp_path / 'vts.sqlite3'}"
    )
    cluster = "Cluster" in backend
    redis_url = request.getfixturevalue("redis_cluster_url") if cluster else REDIS_URL
    if cluster:
        request.addfinalizer(lambda: asyncio.run(delete_cluster_prefix(redis_url, prefix)))
    client = make_client(
        model_path=serving_model_path,
        redis_url=redis_url,
        redis_cluster=cluster,
        redis_key_prefix=prefix,
        database_url=database,
        verification_interval_s=0,
    )
    mmsi, frame, *_ = _vessels()[0]
    rows = list(frame.iter_rows(named=True))
    cut = rows[0]["t_s"] + 11 * 3600  # 11 h of history, then 5 h that make the points due

    def post(part: list[dict[str, object]]) -> None:
        body = {
            "reports": [
                {
                    "mmsi": mmsi,
                    "timestamp": format_timestamp(r["t_s"]),
                    "lat": r["lat"],
                    "lon": r["lon"],
                }
                for r in part
            ]
        }
        r = client.post("/v1/positions/batch", json=body)
        assert r.status_code == 200, r.text

    post([r for r in rows if r["t_s"] <= cut])
    since = (datetime.now(UTC) - timedelta(seconds=5)).isoformat()
    forecast = client.post("/v1/forecasts", json={"mmsis": [mmsi], "horizon_h": 4})
    assert forecast.status_code == 200 and forecast.json()["forecasts"], forecast.text
    post([r for r in rows if cut < r["t_s"] <= cut + 5 * 3600])
    client.app.state.operations.writer.flush(timeout_s=10.0)  # type: ignore[attr-defined]

    def scored() -> int:
        answer = client.get("/v1/verification", params={"since": since})
        assert answer.status_code == 200, answer.text
        return sum(h["n"] for m in answer.json()["by_method"].values() for h in m.values())

    time.sleep(1.5)
    assert scored() == 0  # the API does not verify

    port = _free_port()
    env = _env(
        VTS_REDIS_URL=redis_url,
        VTS_REDIS_CLUSTER=str(cluster).lower(),
        VTS_REDIS_KEY_PREFIX=prefix,
        VTS_DATABASE_URL=database,
        VTS_MODEL_PATH=str(serving_model_path),
    )
    command = [sys.executable, "-m", "service.cli", "verify", "--interval-s", "0.2"]
    worker = subprocess.Popen(
        [*command, "--metrics-port", str(port)],
        env=env,
        cwd=PROJECT_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while scored() < 8 and time.monotonic() < deadline and worker.poll() is None:
            time.sleep(0.3)
        # 4 served points and their 4 constant-velocity references
        assert scored() == 8, worker.stderr.read() if worker.poll() is not None else ""
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            text = r.read().decode()
        totals = [
            float(line.rsplit(" ", 1)[1])
            for line in text.splitlines()
            if line.startswith("vts_forecast_scored_total{")
        ]
        assert sum(totals) == 4  # the served points (the references have no radius)
        registry = open_database(database)
        try:
            with registry.session() as session:
                (model,) = list_models(session)
                assert model.load_count == 1  # the API's load: the worker only looked it up
        finally:
            registry.dispose()
        served = {
            line.split("{")[0].split(" ")[0] for line in text.splitlines() if line[:4] == "vts_"
        }
        assert "vts_model_loaded" not in served and "vts_reports_ingested_total" not in served
    finally:
        worker.send_signal(signal.SIGTERM)
        try:
            _, err = worker.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            worker.kill()
            raise
    assert worker.returncode == 0, err
    assert "Traceback" not in err


def test_the_worker_says_what_it_scored_every_progress_interval(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The loop's own behaviour, on stand-ins for the verifier and the store: each cycle polls
    the index and runs the verifier; a progress line sums the score rows since the last one;
    a store failure is logged once and the same interval is read again; stop ends the loop."""
    from service.errors import StoreUnavailableError
    from service.verify_worker import VerifyWorker

    class Verifier:
        interval_s = 0.01
        queued = 3

        def __init__(self) -> None:
            self.cycles = 0
            self.notified: list[dict[int, float]] = []

        def notify(self, latest: dict[int, float]) -> None:
            self.notified.append(latest)

        async def run_once(self) -> int:
            self.cycles += 1
            return 5

        async def refresh_recalibration(self) -> None:
            return None

    class Store:
        def __init__(self) -> None:
            self.since: list[float] = []
            self.fail = True

        async def heard_since(self, since_s: float) -> dict[int, float]:
            self.since.append(since_s)
            if self.fail:
                self.fail = False
                raise StoreUnavailableError("Redis is unavailable: test")
            return {m: t for m, t in {111: 100.0, 222: 120.0}.items() if t > since_s}

        async def latest_fix_times(self, mmsis: list[int]) -> dict[int, float]:
            return {m: 50.0 for m in mmsis}

    verifier, store = Verifier(), Store()
    worker = VerifyWorker(verifier, store, overlap_s=5.0)  # type: ignore[arg-type]

    async def run() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(worker.run(stop, progress_s=0.05))
        while verifier.cycles < 12:
            await asyncio.sleep(0.01)
        stop.set()
        await asyncio.wait_for(task, timeout=5)

    with caplog.at_level("INFO", logger="vts.verify"):
        asyncio.run(run())
    assert store.since[:3] == [-float("inf"), -float("inf"), 115.0]  # failed read retried
    assert verifier.notified == [{111: 50.0, 222: 50.0}]  # the same times: queued once
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "vessel index" in warnings[0].getMessage()
    lines = [r.getMessage() for r in caplog.records if "score rows written" in r.getMessage()]
    assert lines and all("vessels queued" in line for line in lines)
    counts = [int(line.split()[1]) for line in lines]
    assert all(c > 0 and c % 5 == 0 for c in counts) and sum(counts) <= 5 * verifier.cycles


def test_the_worker_hears_a_replica_whose_clock_is_behind() -> None:
    """Two replicas stamp the vessel index with their own clocks; one is 30 s behind. Every
    vessel whose time changed is queued once per change, the lagging replica's too, on real
    Redis through the store's own index."""
    from service.verify_worker import VerifyWorker
    from service.window_store import RedisWindowStore, WindowPolicy

    class Verifier:
        interval_s = 1.0
        queued = 0

        def __init__(self) -> None:
            self.notified: list[set[int]] = []

        def notify(self, latest: dict[int, float]) -> None:
            self.notified.append(set(latest))

    async def run() -> list[set[int]]:
        prefix = test_prefix()
        store = RedisWindowStore.from_url(REDIS_URL, prefix=prefix, policy=WindowPolicy())
        verifier = Verifier()
        worker = VerifyWorker(verifier, store)  # type: ignore[arg-type]
        index = f"{prefix}:vessels"
        try:
            for m in (1, 2):  # windows, so that each vessel has a latest fix time
                await store.client.set(store.window_key(m), b"\x10\x00\x00\x00" + b"\x00" * 17)
            await store.client.zadd(index, {"1": 1_000.0})  # the replica on time
            await worker.poll()
            await store.client.zadd(index, {"2": 970.0})  # the one 30 s behind
            await worker.poll()
            await worker.poll()  # nothing changed
            await store.client.zadd(index, {"1": 1_001.0, "2": 971.0})
            await worker.poll()
        finally:
            await store.aclose()
            await delete_prefix(REDIS_URL, prefix)
        return verifier.notified

    assert asyncio.run(run()) == [{1}, {2}, {1, 2}]
