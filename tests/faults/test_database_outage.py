"""PostgreSQL goes away under a running service: forecasts are still served, readiness reports
the database down, and the forecast log catches up when it returns (nothing dropped)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from service.app import create_app
from service.config import Settings
from service.db import repository as repo
from service.db.migrate import open_database
from tests.faults.tcp_proxy import TcpProxy
from tests.service.actor_factory import build_actor
from tests.service.db.conftest import pg_url as pg_url
from tests.service.report_factory import steaming_north

T0 = datetime(2020, 6, 30, 0, 0, tzinfo=UTC)
MMSI = 367_100_001


def _reports(n: int) -> list[dict[str, object]]:
    return steaming_north(n, MMSI, T0)


@pytest.fixture
def proxy() -> Iterator[TcpProxy]:
    p = TcpProxy(5432)
    yield p
    p.down()


@pytest.mark.postgres
def test_forecasts_survive_a_database_outage(tmp_path: Path, pg_url: str, proxy: TcpProxy) -> None:
    model = tmp_path / "actor.onnx"
    build_actor(model)
    proxied = make_url(pg_url).set(port=proxy.port).render_as_string(hide_password=False)
    settings = Settings(database_url=proxied, model_path=model)
    reports = _reports(70 + 26)
    later = iter(reports[70:])

    def report_then_forecast(client: TestClient) -> int:
        """A new report, then its forecast: each forecast is computed (not a cache hit), so each
        one is a new entry of the forecast log."""
        assert client.post("/v1/positions", json=next(later)).status_code == 202
        assert client.get(f"/v1/vessels/{MMSI}/forecast").status_code == 200
        # Asked again before the next report: the same forecast, served from the cache and not
        # logged a second time.
        assert client.get(f"/v1/vessels/{MMSI}/forecast").status_code == 200
        return 1

    with TestClient(create_app(settings)) as client:
        ops = client.app.state.operations  # type: ignore[attr-defined]
        ops.writer.max_backoff_s = 0.2  # retry quickly in the test
        assert client.post("/v1/positions/batch", json={"reports": reports[:70]}).status_code == 200
        served = 0
        for _ in range(5):
            served += report_then_forecast(client)
        assert ops.writer.flush(timeout_s=10)

        proxy.down()
        started = time.monotonic()
        for _ in range(20):
            served += report_then_forecast(client)
        assert client.post("/v1/positions", json=next(later)).status_code == 202
        batch = client.post("/v1/forecasts", json={"mmsis": [MMSI], "horizon_h": 4})
        assert batch.status_code == 200 and len(batch.json()["forecasts"]) == 1
        served += 1
        assert time.monotonic() - started < 10, "forecasts must not wait on the database"
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["database"] is False
        log_query = client.get(
            f"/v1/vessels/{MMSI}/forecasts", params={"since": "2020-01-01T00:00Z"}
        )
        assert log_query.status_code == 503 and "retry-after" in log_query.headers
        deadline = time.monotonic() + 10
        while ops.writer.write_failures_total == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ops.writer.write_failures_total > 0 and ops.writer.pending == 21

        proxy.up()
        assert ops.writer.flush(timeout_s=20)
        assert client.get("/readyz").json()["checks"]["database"] is True
        metrics = client.get("/metrics").text
        assert f"vts_forecast_log_written_total {float(served)}" in metrics
        assert "vts_forecast_log_dropped_total 0.0" in metrics
        replay = client.get(
            f"/v1/vessels/{MMSI}/forecasts", params={"since": "2020-01-01T00:00:00Z", "limit": 100}
        )
        assert replay.status_code == 200 and len(replay.json()["forecasts"]) == served

    direct = open_database(pg_url)
    with direct.session() as s:
        assert repo.count_forecasts(s) == served
    direct.dispose()
