"""The forecast-log writer: batching, retention, and a real database going down and back."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from sqlalchemy.engine import make_url

from service.db import repository as repo
from service.db.engine import Database
from service.db.forecast_log import ForecastLogCollector, ForecastLogWriter, record_from_forecast
from service.db.migrate import open_database
from tests.faults.tcp_proxy import TcpProxy

T0 = datetime(2020, 6, 30, 2, 7, 55, tzinfo=UTC)


def forecast(mmsi: int, minute: int = 0, method: str = "cnn-ppo") -> dict[str, Any]:
    """A forecast in the API's JSON shape."""
    origin = T0 + timedelta(minutes=minute)
    return {
        "mmsi": mmsi,
        "method": method,
        "model_version": "v1",
        "origin": {"timestamp": origin.strftime("%Y-%m-%dT%H:%M:%SZ"), "lat": 47.5, "lon": -122.3},
        "points": [
            {
                "horizon_h": k,
                "timestamp": (origin + timedelta(hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "lat": 47.5 + 0.1 * k,
                "lon": -122.3,
            }
            for k in range(1, 5)
        ],
        "history_h": 10.0,
    }


def _count(db: Database) -> int:
    with db.session() as s:
        return repo.count_forecasts(s)


def _wait(predicate: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def test_record_keeps_what_was_served() -> None:
    issued = datetime(2026, 1, 1, tzinfo=UTC)
    rec = record_from_forecast(
        forecast(7, minute=3, method="constant-velocity"), issued_at=issued, model_id=4
    )
    assert rec.mmsi == 7 and rec.method == "constant-velocity" and rec.model_id == 4
    assert rec.origin_time == T0 + timedelta(minutes=3)
    assert rec.points[0]["timestamp"] == "2020-06-30T03:10:55Z"
    assert rec.issued_at == issued and rec.history_h == 10.0


def test_batched_writes_reach_the_database(sqlite_url: str) -> None:
    db = open_database(sqlite_url)
    writer = ForecastLogWriter(db, retention_s=86_400, batch_size=200, flush_interval_s=0.05)
    writer.start()
    try:
        for start in range(0, 1000, 100):
            writer.submit(forecast(100 + i % 10, minute=i) for i in range(start, start + 100))
        assert writer.flush(timeout_s=20)
        assert _count(db) == 1000 == writer.written_total
        with db.session() as s:
            got = repo.forecasts_for_vessel(s, mmsi=103, since=T0, limit=1000)
        assert len(got) == 100
        assert got[0].points == forecast(103, minute=3)["points"]
        assert writer.dropped_total == 0
    finally:
        writer.stop()
        db.dispose()


def test_retention_cleanup_runs_in_the_writer(sqlite_url: str) -> None:
    db = open_database(sqlite_url)
    now = [datetime(2026, 1, 1, tzinfo=UTC)]
    writer = ForecastLogWriter(
        db, retention_s=3600, flush_interval_s=0.02, cleanup_interval_s=0.0, clock=lambda: now[0]
    )
    writer.start()
    try:
        writer.submit([forecast(1), forecast(2)])
        assert writer.flush()
        now[0] += timedelta(hours=2)  # both entries are now older than the retention
        writer.submit([forecast(3)])
        assert _wait(lambda: writer.deleted_total == 2)
        with db.session() as s:
            assert [e.mmsi for e in repo.forecasts_for_vessel(s, mmsi=3, since=T0)] == [3]
            assert repo.count_forecasts(s) == 1
    finally:
        writer.stop()
        db.dispose()


@pytest.fixture
def pg_behind_proxy(pg_url: str) -> Iterator[tuple[Database, Database, TcpProxy]]:
    """(database through a cuttable proxy, direct database, the proxy)."""
    direct = open_database(pg_url)
    proxy = TcpProxy(5432)
    proxied = Database(make_url(pg_url).set(port=proxy.port))
    yield proxied, direct, proxy
    proxy.down()
    proxied.dispose()
    direct.dispose()


@pytest.mark.postgres
def test_database_outage_is_caught_up(pg_behind_proxy: tuple[Database, Database, TcpProxy]) -> None:
    proxied, direct, proxy = pg_behind_proxy
    writer = ForecastLogWriter(
        proxied, retention_s=86_400, flush_interval_s=0.05, max_backoff_s=0.2
    )
    writer.start()
    try:
        writer.submit(forecast(1, minute=i) for i in range(100))
        assert writer.flush()
        proxy.down()
        t = time.monotonic()
        writer.submit(forecast(2, minute=i) for i in range(300))
        assert time.monotonic() - t < 1.0, "submit must not wait on the database"
        assert _wait(lambda: writer.write_failures_total >= 2)
        assert not writer.database_ok and writer.pending == 300
        proxy.up()
        assert writer.flush(timeout_s=20)
        assert writer.database_ok
        assert _count(direct) == 400 == writer.written_total
        assert writer.dropped_total == 0
    finally:
        writer.stop()


@pytest.mark.postgres
def test_overflow_while_down_is_counted_exactly(
    pg_behind_proxy: tuple[Database, Database, TcpProxy],
) -> None:
    proxied, direct, proxy = pg_behind_proxy
    writer = ForecastLogWriter(
        proxied,
        retention_s=86_400,
        capacity=100,
        batch_size=50,
        flush_interval_s=0.05,
        max_backoff_s=0.2,
    )
    registry = CollectorRegistry()
    registry.register(ForecastLogCollector(writer))
    proxy.down()
    writer.start()
    try:
        writer.submit(forecast(5, minute=i) for i in range(250))
        assert writer.dropped_total == 150 and writer.pending == 100
        text = generate_latest(registry).decode()
        assert "vts_forecast_log_dropped_total 150.0" in text
        assert "vts_forecast_log_pending 100.0" in text
        proxy.up()
        assert writer.flush(timeout_s=20)
        assert _count(direct) == 100
        text = generate_latest(registry).decode()
        assert "vts_forecast_log_written_total 100.0" in text
        assert "vts_forecast_log_database_up 1.0" in text
    finally:
        writer.stop()


@pytest.mark.postgres
def test_stop_while_down_counts_the_unwritten(
    pg_behind_proxy: tuple[Database, Database, TcpProxy],
) -> None:
    proxied, _direct, proxy = pg_behind_proxy
    writer = ForecastLogWriter(
        proxied, retention_s=86_400, flush_interval_s=0.05, max_backoff_s=0.2
    )
    proxy.down()
    writer.start()
    writer.submit(forecast(9, minute=i) for i in range(40))
    assert _wait(lambda: writer.write_failures_total >= 1)
    writer.stop(timeout_s=2)
    assert writer.written_total == 0 and writer.dropped_total == 40 and writer.pending == 0


@pytest.mark.parametrize(
    ("served", "logged"),
    [
        ("2020-06-30T03:10:55Z", "2020-06-30T03:10:55Z"),  # what the service serves: kept
        ("2020-06-30T03:10:55.750Z", "2020-06-30T03:10:55Z"),  # fractions: cut to the second
        ("2020-06-30T05:10:55+02:00", "2020-06-30T03:10:55Z"),  # an offset: to UTC
        ("2020-06-30T03:10:55", "2020-06-30T03:10:55Z"),  # naive: UTC
        (datetime(2020, 6, 30, 3, 10, 55, tzinfo=UTC), "2020-06-30T03:10:55Z"),
    ],
)
def test_point_timestamps_are_logged_in_one_form(served: Any, logged: str) -> None:
    body = forecast(7)
    body["points"][0]["timestamp"] = served
    rec = record_from_forecast(body, issued_at=T0, model_id=None)
    assert rec.points[0]["timestamp"] == logged


def test_a_point_timestamp_that_is_not_a_time_is_refused() -> None:
    """A malformed timestamp of the served shape is not waved through by the kept-as-is path."""
    with pytest.raises(ValueError):
        record_from_forecast(
            {**forecast(7), "points": [{**forecast(7)["points"][0], "timestamp": "tomorrow"}]},
            issued_at=T0,
            model_id=None,
        )
    body = forecast(7)
    body["points"][0]["timestamp"] = "2020-06-30 03:10:55Z"  # 20 characters, no "T"
    assert record_from_forecast(body, issued_at=T0, model_id=None).points[0]["timestamp"] == (
        "2020-06-30T03:10:55Z"
    )


def test_record_from_the_internal_forecast() -> None:
    from service.forecasting import Forecast, ForecastPoint, Method

    origin_s = T0.timestamp()
    internal = Forecast(
        mmsi=366_000_001,
        method=next(iter(Method)),
        model_version=None,
        origin_t_s=origin_s,
        origin_lat_deg=40.5,
        origin_lon_deg=-74.0,
        points=tuple(
            ForecastPoint(
                horizon_h=k,
                t_s=origin_s + 3600 * k,
                lat_deg=40.5 + k,
                lon_deg=-74.0,
                radius90_km=2.5 * k,
            )
            for k in (1, 2)
        ),
        history_h=3,
    )
    rec = record_from_forecast(internal, issued_at=T0, model_id=None)
    assert rec.origin_time == T0 and rec.method == str(next(iter(Method)))
    assert rec.points[1] == {
        "horizon_h": 2,
        "timestamp": "2020-06-30T04:07:55Z",
        "lat": 42.5,
        "lon": -74.0,
        "radius90_km": 5.0,
    }
    assert rec.history_h == 3.0 and rec.model_version is None
