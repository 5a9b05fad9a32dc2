"""The app on the real Redis store: same answers as in-process, 503 + Retry-After, recovery."""

from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient

from tests.service.stores import REDIS_URL, delete_prefix, test_prefix
from tests.service.test_api_forecasts import MMSI, reports

pytestmark = pytest.mark.redis


@pytest.fixture()
def prefix() -> Iterator[str]:
    name = test_prefix()
    yield name
    asyncio.run(delete_prefix(REDIS_URL, name))


def test_redis_store_answers_like_the_in_process_store(
    make_client: Callable[..., TestClient], prefix: str
) -> None:
    on_redis = make_client(redis_url=REDIS_URL, redis_key_prefix=prefix)
    in_process = make_client()
    batch = reports(MMSI, 11 * 60) + reports(MMSI + 1, 45, sog=9.0, cog=10.0)
    batch.append({**batch[3], "lat": 42.0})  # a conflicting fix
    answers = [
        c.post("/v1/positions/batch", json={"reports": batch}).json()
        for c in (on_redis, in_process)
    ]
    assert answers[0] == answers[1] and answers[0]["accepted"] == len(batch) - 1
    for path in (f"/v1/vessels/{MMSI}/track", f"/v1/vessels/{MMSI}/forecast"):
        got = [c.get(path).json() for c in (on_redis, in_process)]
        assert got[0] == got[1]
    body = {"mmsis": [MMSI, MMSI + 1, MMSI + 2], "horizon_h": 4}
    got = [c.post("/v1/forecasts", json=body).json() for c in (on_redis, in_process)]
    assert got[0] == got[1]
    assert [f["method"] for f in got[0]["forecasts"]] == ["cnn-ppo", "dead-reckoning"]
    keys = redis.Redis.from_url(REDIS_URL).keys(f"{prefix}:*")
    assert sorted(keys) == sorted(
        [
            f"{prefix}:{{{MMSI}}}:w".encode(),
            f"{prefix}:{{{MMSI}}}:f".encode(),  # window generation and cached forecasts
            f"{prefix}:{{{MMSI + 1}}}:w".encode(),
            f"{prefix}:{{{MMSI + 1}}}:f".encode(),
            f"{prefix}:vessels".encode(),
        ]
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_redis(port: int, workdir: Path) -> subprocess.Popen[bytes]:
    server = shutil.which("redis-server")
    assert server, "redis-server must be installed (scripts/ensure_services.sh uses it)"
    proc = subprocess.Popen(
        [
            server,
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
            "--dir",
            str(workdir),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    client = redis.Redis(port=port, socket_connect_timeout=0.2)
    for _ in range(100):
        try:
            if client.ping():
                return proc
        except redis.ConnectionError:
            time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"redis-server did not start on port {port}")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    proc.wait(timeout=10)


def test_redis_outage_is_503_with_retry_after_and_recovers(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    port = _free_port()
    proc = _start_redis(port, tmp_path)
    try:
        client = make_client(redis_url=f"redis://127.0.0.1:{port}/0", retry_after_s=7)
        ok: dict[str, Any] = {"reports": reports(MMSI, 30)}
        assert client.post("/v1/positions/batch", json=ok).json()["accepted"] == 16
        assert client.get("/readyz").json()["checks"]["store"] is True

        _stop(proc)
        for path, body in (("/v1/positions/batch", ok), ("/v1/positions", ok["reports"][0])):
            r = client.post(path, json=body)
            assert r.status_code == 503 and r.headers["Retry-After"] == "7"
            assert "nothing was stored" in r.json()["detail"]
        r = client.get("/readyz")
        assert r.status_code == 503 and r.headers["Retry-After"] == "7"
        assert r.json()["checks"]["store"] is False
        assert client.get(f"/v1/vessels/{MMSI}/forecast").status_code == 503
        metrics = client.get("/metrics").text
        assert 'vts_reports_ingested_total{result="store_unavailable"} 17.0' in metrics

        proc = _start_redis(port, tmp_path)  # an empty Redis: the script cache is gone too
        assert client.get("/readyz").json()["checks"]["store"] is True
        r = client.post("/v1/positions/batch", json=ok)
        assert r.status_code == 200 and r.json()["accepted"] == 16
        f = client.get(f"/v1/vessels/{MMSI}/forecast")
        assert f.status_code == 200 and f.json()["method"] == "stay-put"
    finally:
        _stop(proc)
