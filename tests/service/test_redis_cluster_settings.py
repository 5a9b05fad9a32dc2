"""``VTS_REDIS_URL`` / ``VTS_REDIS_CLUSTER`` that cannot work: refused in one line, or 503."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.config import PROJECT_ROOT, Settings
from service.resources import redis_url_problem
from tests.service.stores import REDIS_URL


def _run(command: str, tmp_path: Path, **settings: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VTS_")}
    env.update(VTS_DATABASE_URL=f"sqlite:///{tmp_path / 'vts.sqlite3'}", **settings)
    args = ["--port", "1"] if command == "serve" else []
    return subprocess.run(
        [sys.executable, "-m", "service.cli", command, *args],
        env=env,
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("command", ["serve", "verify"])
@pytest.mark.parametrize(
    ("settings", "said"),
    [
        ({"VTS_REDIS_URL": "http://127.0.0.1:6379"}, "cannot name a Redis server"),
        (
            {"VTS_REDIS_URL": "redis://:secret@127.0.0.1:6379/1", "VTS_REDIS_CLUSTER": "true"},
            "cannot name a Redis Cluster node: Argument 'db' must be 0",
        ),
    ],
)
def test_a_redis_url_that_cannot_work_is_refused_in_one_line(
    tmp_path: Path, command: str, settings: dict[str, str], said: str
) -> None:
    done = _run(command, tmp_path, **settings)
    assert done.returncode == 2, done.stderr[-2000:]
    assert f"vts {command}: VTS_REDIS_URL {said}" in done.stderr
    assert "Traceback" not in done.stderr and "secret" not in done.stderr
    assert not (tmp_path / "vts.sqlite3").exists()  # refused before touching anything


def test_a_usable_redis_url_has_no_problem() -> None:
    assert redis_url_problem(Settings(redis_url=None)) is None
    assert redis_url_problem(Settings(redis_url=REDIS_URL)) is None
    assert (
        redis_url_problem(Settings(redis_url="redis://127.0.0.1:7000", redis_cluster=True)) is None
    )


@pytest.mark.redis
def test_the_cluster_flag_on_a_plain_redis_is_503_not_500(
    make_client: Callable[..., TestClient],
) -> None:
    """``VTS_REDIS_CLUSTER=true`` pointed at a plain Redis: not ready, and ingest and forecasts
    answer 503 with Retry-After (the client reaches no cluster), never a 500."""
    client = make_client(redis_url=REDIS_URL, redis_cluster=True, retry_after_s=7)
    ready = client.get("/readyz")
    assert ready.status_code == 503 and ready.json()["checks"]["store"] is False
    report = {"mmsi": 367_000_001, "timestamp": "2026-12-25T10:00:00Z", "lat": 40.0, "lon": -70.0}
    for r in (
        client.post("/v1/positions", json=report),
        client.post("/v1/positions/batch", json={"reports": [report]}),
        client.get("/v1/vessels/367000001/forecast"),
        client.post("/v1/forecasts", json={"mmsis": [367_000_001], "horizon_h": 4}),
    ):
        assert r.status_code == 503, r.text
        assert r.headers["Retry-After"] == "7"
