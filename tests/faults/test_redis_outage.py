"""Kill Redis while ingest runs, then bring it back: 503 + Retry-After, readiness false, nothing
crashes; the service recovers by itself and a client that retried has lost nothing."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from tests.faults.redis_server import RedisServer
from tests.service.actor_factory import build_actor

T0 = datetime(2020, 6, 30, 0, 0, tzinfo=UTC)
VESSELS = [366_000_100 + k for k in range(20)]
STEPS = 60  # one report per vessel every 10 min: 10 h, each in its own 300 s slot
KILL_AT = 20  # Redis is killed once the feeder reaches this batch
BATCH_TIMEOUT_S = 30.0  # longest a batch may be retried


def _batch(step: int) -> list[dict[str, object]]:
    """One report of every vessel at ``T0 + 10 min * step``; about 10 kn north-east."""
    t = (T0 + timedelta(minutes=10 * step)).strftime("%Y-%m-%dT%H:%M:%SZ")
    return [
        {"mmsi": m, "timestamp": t, "lat": 40.0 + 0.02 * step + 0.1 * k, "lon": -73.0 + 0.02 * step}
        for k, m in enumerate(VESSELS)
    ]


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[RedisServer]:
    server = RedisServer(tmp_path / "redis")
    server.start()
    yield server
    server.kill()


@pytest.mark.redis
def test_redis_killed_during_ingest_and_restarted(
    tmp_path: Path, redis_server: RedisServer
) -> None:
    model = tmp_path / "models" / "actor.onnx"
    build_actor(model)
    settings = Settings(
        redis_url=redis_server.url,
        redis_key_prefix=f"vts-fault-{secrets.token_hex(4)}",
        database_url=f"sqlite:///{tmp_path / 'vts.sqlite3'}",
        model_path=model,
        retry_after_s=1,
    )
    unavailable: list[str] = []
    failures: list[str] = []
    passed_kill_point = threading.Event()
    done = threading.Event()
    with TestClient(create_app(settings)) as client:

        def ingest() -> None:
            """A console's feeder: send each batch until it is accepted, honour 503s."""
            try:
                for step in range(STEPS):
                    if step == KILL_AT:
                        passed_kill_point.set()
                    deadline = time.monotonic() + BATCH_TIMEOUT_S
                    while True:
                        r = client.post("/v1/positions/batch", json={"reports": _batch(step)})
                        if r.status_code == 200:
                            body = r.json()
                            # a retried batch may have been stored before the failure: duplicates
                            assert not body["rejected"] or all(
                                "duplicate" in x["error"] for x in body["rejected"]
                            ), body
                            break
                        assert r.status_code == 503, r.text
                        assert r.headers["retry-after"] == "1"
                        assert "Traceback" not in r.text
                        unavailable.append(r.text)
                        assert time.monotonic() < deadline, "no recovery after Redis returned"
                        time.sleep(0.05)  # Retry-After scaled down for the test
                    time.sleep(0.01)
            except BaseException as exc:
                failures.append(repr(exc))
            finally:
                done.set()

        feeder = threading.Thread(target=ingest, daemon=True)
        feeder.start()
        assert passed_kill_point.wait(30)
        redis_server.kill()  # while the feeder is sending
        deadline = time.monotonic() + 20
        while len(unavailable) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(unavailable) >= 3, "ingest did not notice Redis was gone"
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["store"] is False
        assert "retry-after" in ready.headers
        assert client.get("/healthz").status_code == 200
        one = client.get(f"/v1/vessels/{VESSELS[0]}/forecast")
        assert one.status_code == 503 and "retry-after" in one.headers
        redis_server.start()  # same port, same append-only file
        assert done.wait(60) and not failures, failures
        assert client.get("/readyz").json()["checks"]["store"] is True
        want = [
            (T0 + timedelta(minutes=10 * s)).strftime("%Y-%m-%dT%H:%M:%SZ") for s in range(STEPS)
        ]
        for mmsi in VESSELS:
            track = client.get(f"/v1/vessels/{mmsi}/track")
            assert track.status_code == 200
            stamps = [p["timestamp"] for p in track.json()["points"]]
            assert stamps == want, f"vessel {mmsi} lost reports"
        assert client.get(f"/v1/vessels/{VESSELS[0]}/forecast").status_code == 200
        assert "vts_store_unavailable_total" in client.get("/metrics").text
