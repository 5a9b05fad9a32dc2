"""``vts serve --workers N``: refused without Redis, N workers sharing one Redis otherwise."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from service.config import PROJECT_ROOT
from tests.service.stores import REDIS_URL, delete_cluster_prefix, delete_prefix, test_prefix
from tests.service.test_api_forecasts import MMSI, reports


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VTS_")}
    env.update(VTS_DATABASE_URL=f"sqlite:///{tmp_path / 'vts.sqlite3'}", **extra)
    return env


def _serve(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", *args],
        env=env,
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("how", ["flag", "env"])
def test_several_workers_without_redis_are_refused(tmp_path: Path, how: str) -> None:
    if how == "flag":
        done = _serve(["--port", "1", "--workers", "2"], _env(tmp_path))
    else:
        done = _serve(["--port", "1"], _env(tmp_path, VTS_WORKERS="3"))
    assert done.returncode == 2
    assert "need a shared window store" in done.stderr and "VTS_REDIS_URL" in done.stderr
    assert not (tmp_path / "vts.sqlite3").exists()  # refused before touching anything


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _request(port: int, path: str, body: Any = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=data, headers={"content-type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.redis
@pytest.mark.parametrize("kind", ["redis", "redis-cluster"])
def test_two_workers_share_one_redis(
    tmp_path: Path, kind: str, request: pytest.FixtureRequest
) -> None:
    """Also on a Redis Cluster (``VTS_REDIS_CLUSTER``): the same answers, never stale."""
    prefix = test_prefix()
    port = _free_port()
    cluster = kind == "redis-cluster"
    url = request.getfixturevalue("redis_cluster_url") if cluster else REDIS_URL
    env = _env(tmp_path, VTS_REDIS_URL=url, VTS_REDIS_KEY_PREFIX=prefix, VTS_WORKERS="2")
    if cluster:
        env["VTS_REDIS_CLUSTER"] = "true"
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
        env=env,
        cwd=PROJECT_ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.time() + 90
        while True:
            try:
                if _request(port, "/readyz")[0] == 200:
                    break
            except OSError:
                pass
            assert time.time() < deadline and proc.poll() is None, (
                tmp_path / "serve.log"
            ).read_text()
            time.sleep(0.2)
        # Both workers started: each loads the model once (the first may answer alone before).
        log_text = (tmp_path / "serve.log").read_text
        while log_text().count("loaded from") < 2:
            assert time.time() < deadline and proc.poll() is None, log_text()
            time.sleep(0.2)
        status, body = _request(port, "/v1/positions/batch", {"reports": reports(MMSI, 11 * 60)})
        assert status == 200 and body["accepted"] == len(reports(MMSI, 11 * 60))
        answers = [_request(port, f"/v1/vessels/{MMSI}/forecast") for _ in range(12)]
        assert all(s == 200 for s, _ in answers)
        assert all(a == answers[0][1] for _, a in answers)
        later = reports(MMSI, 11 * 60 + 2, every_min=11 * 60 + 2)[-1]
        assert _request(port, "/v1/positions", later)[0] == 202
        for _ in range(6):  # whichever worker answers, it starts from the new report
            status, got = _request(port, f"/v1/vessels/{MMSI}/forecast")
            assert status == 200 and got["origin"]["timestamp"] == later["timestamp"]
        assert log_text().count("loaded from") == 2
        # /metrics on whichever worker answers counts the requests of both (multi-process mode).
        for _ in range(4):
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
                text = r.read().decode()
            forecasts = sum(
                float(line.rsplit(" ", 1)[1])
                for line in text.splitlines()
                if line.startswith("vts_http_requests_total{")
                and 'route="/v1/vessels/{mmsi}/forecast"' in line
                and 'status="200"' in line
            )
            assert forecasts == 18, text
            assert "vts_model_loaded 1.0" in text, text
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()
        asyncio.run((delete_cluster_prefix if cluster else delete_prefix)(url, prefix))
