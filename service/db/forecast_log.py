"""The forecast-log writer: batched inserts off the request path, surviving a database outage.

Request handlers call :meth:`ForecastLogWriter.submit` (the app's ``forecast_sink``), which only
appends the served forecast objects to a bounded in-memory buffer and never blocks or raises. A
daemon thread turns them into rows and inserts them in batches; while the database is down it
keeps the entries and retries with backoff, so the log catches up when the database returns.
What does not fit the buffer (``capacity``) is dropped and counted exactly, as is whatever is
still unwritten when the process stops; both show on ``/metrics``
(``vts_forecast_log_dropped_total``). The same thread deletes entries older than the retention.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from datetime import UTC, datetime, timedelta
from typing import Any, Final

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from service.db.engine import Database
from service.db.repository import ForecastRecord, delete_forecasts_before, insert_forecasts

log = logging.getLogger("vts.forecast_log")


def utc_now() -> datetime:
    """The server clock as an aware UTC datetime."""
    return datetime.now(UTC)


def parse_time(value: Any) -> datetime:
    """An aware UTC datetime from a datetime or an RFC 3339 string (``Z`` accepted)."""
    if isinstance(value, datetime):
        return value if value.tzinfo is not None else value.replace(tzinfo=UTC)
    text = str(value)
    parsed = datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith("Z") else text)
    return parsed if parsed.tzinfo is not None else parsed.replace(tzinfo=UTC)


def _as_dict(forecast: Any) -> dict[str, Any]:
    if isinstance(forecast, dict):
        return forecast
    dump = getattr(forecast, "model_dump", None)
    if callable(dump):
        result: dict[str, Any] = dump(mode="json")
        return result
    raise TypeError(f"cannot log a forecast of type {type(forecast).__name__}")


#: Length of the log's timestamps, ``YYYY-MM-DDTHH:MM:SSZ``.
_RFC3339_LEN: Final = 20


def _rfc3339(value: Any) -> str:
    """RFC 3339 UTC to the second with a ``Z``. A string already in that form (what the service
    serves: ``service.report_validation.format_timestamp`` of whole seconds) is kept as it is,
    without parsing it back (the writer's largest cost per point before)."""
    if (
        type(value) is str
        and len(value) == _RFC3339_LEN
        and value[10] == "T"
        and value[-1] == "Z"
        and value[:4].isdigit()
    ):
        return value
    return parse_time(value).astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def record_from_forecast(
    forecast: Any, *, issued_at: datetime, model_id: int | None
) -> ForecastRecord:
    """Build the log row of one served forecast.

    Takes the service's internal forecast (``service.forecasting.Forecast``: epoch-second and
    ``*_deg`` fields), the API's forecast model, or its JSON dict (which may carry
    ``radius_multiplier``, the live recalibration's factor per point, not part of the answer).
    """
    if hasattr(forecast, "origin_t_s"):
        return ForecastRecord(
            mmsi=int(forecast.mmsi),
            origin_time=datetime.fromtimestamp(float(forecast.origin_t_s), UTC),
            origin_lat=float(forecast.origin_lat_deg),
            origin_lon=float(forecast.origin_lon_deg),
            points=tuple(
                {
                    "horizon_h": int(p.horizon_h),
                    "timestamp": _rfc3339(datetime.fromtimestamp(float(p.t_s), UTC)),
                    "lat": float(p.lat_deg),
                    "lon": float(p.lon_deg),
                    "radius90_km": float(p.radius90_km),
                }
                for p in forecast.points
            ),
            method=str(forecast.method),
            model_version=None if forecast.model_version is None else str(forecast.model_version),
            history_h=float(forecast.history_h),
            issued_at=issued_at,
            model_id=model_id,
        )
    data = _as_dict(forecast)
    origin = data["origin"]
    points = tuple(
        {
            "horizon_h": int(p["horizon_h"]),
            "timestamp": _rfc3339(p["timestamp"]),
            "lat": float(p["lat"]),
            "lon": float(p["lon"]),
            **({} if p.get("radius90_km") is None else {"radius90_km": float(p["radius90_km"])}),
        }
        for p in data["points"]
    )
    return ForecastRecord(
        mmsi=int(data["mmsi"]),
        origin_time=parse_time(origin["timestamp"]),
        origin_lat=float(origin["lat"]),
        origin_lon=float(origin["lon"]),
        points=points,
        method=str(data["method"]),
        model_version=None if data.get("model_version") is None else str(data["model_version"]),
        history_h=float(data.get("history_h") or 0.0),
        issued_at=issued_at,
        model_id=model_id,
        radius_multiplier=_multiplier(data.get("radius_multiplier"), len(points)),
    )


def _multiplier(value: Any, n: int) -> tuple[float, ...] | None:
    """The per-point recalibration factors a computed forecast carries to the log (the forecast
    cache adds them beside the served body), one per point; None when unscaled."""
    if value is None:
        return None
    factors = tuple(float(x) for x in value)[:n]
    return factors if len(factors) == n else None


class ForecastLogWriter:
    """Bounded buffer + one writer thread; see the module docstring."""

    def __init__(
        self,
        database: Database,
        *,
        retention_s: int,
        model_id: int | None = None,
        capacity: int = 100_000,
        batch_size: int = 1_000,
        flush_interval_s: float = 0.5,
        cleanup_interval_s: float = 600.0,
        max_backoff_s: float = 5.0,
        clock: Callable[[], datetime] = utc_now,
    ) -> None:
        """``capacity``: entries held while the database is slow or down (beyond: dropped);
        ``batch_size``: most rows per INSERT; ``flush_interval_s``: longest wait before a partial
        batch is written; ``cleanup_interval_s``: seconds between retention sweeps;
        ``max_backoff_s``: longest pause between retries while the database is down."""
        assert capacity >= batch_size >= 1, "need capacity >= batch_size >= 1"
        self.database = database
        self.retention_s = retention_s
        self.model_id = model_id
        self.capacity = capacity
        self.batch_size = batch_size
        self.flush_interval_s = flush_interval_s
        self.cleanup_interval_s = cleanup_interval_s
        self.max_backoff_s = max_backoff_s
        self.clock = clock
        self._buffer: deque[tuple[datetime, Any]] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._discarded = False
        self._thread: threading.Thread | None = None
        self.submitted_total = 0
        """Entries accepted into the buffer."""
        self.written_total = 0
        """Entries inserted into the database."""
        self.dropped_total = 0
        """Entries lost: buffer full, unconvertible, or unwritten at shutdown."""
        self.write_failures_total = 0
        """Failed write attempts (each retried unless the process stops)."""
        self.deleted_total = 0
        """Entries removed by retention."""
        self.database_ok = True
        """Whether the last write attempt succeeded."""
        self._next_cleanup = 0.0

    # -- the sink side (request path) --------------------------------------------------------

    def submit(self, forecasts: Iterable[Any]) -> None:
        """Queue served forecasts for the log; never blocks on the database, never raises."""
        now = self.clock()
        with self._cond:
            for forecast in forecasts:
                if len(self._buffer) >= self.capacity:
                    self.dropped_total += 1
                    continue
                self._buffer.append((now, forecast))
                self.submitted_total += 1
            if len(self._buffer) >= self.batch_size:
                self._cond.notify()

    @property
    def pending(self) -> int:
        """Entries buffered, not yet written."""
        return len(self._buffer)

    # -- the writer thread -------------------------------------------------------------------

    def start(self) -> None:
        """Start the writer thread (idempotent)."""
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="forecast-log", daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Flush what the database takes within ``timeout_s``; count the rest as dropped."""
        thread = self._thread
        if thread is None:
            return
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        thread.join(timeout_s)
        self._thread = None
        with self._cond:
            if self._buffer:
                lost = len(self._buffer)
                self._buffer.clear()
                self._discarded = True  # a write still in flight corrects the count
                self.dropped_total += lost
                log.warning("forecast log: %d entries unwritten at shutdown (dropped)", lost)

    def flush(self, *, timeout_s: float = 10.0) -> bool:
        """Wait until the buffer is empty (tests, shutdown); True if it emptied in time."""
        deadline = time.monotonic() + timeout_s
        while self._buffer and time.monotonic() < deadline:
            with self._cond:
                self._cond.notify()
            time.sleep(0.02)
        return not self._buffer

    def _run(self) -> None:
        backoff_s = 0.0
        pause = threading.Event()
        while True:
            with self._cond:
                if not self._stopping and len(self._buffer) < self.batch_size:
                    self._cond.wait(self.flush_interval_s)
                stopping = self._stopping
                batch = [self._buffer[i] for i in range(min(self.batch_size, len(self._buffer)))]
            if batch:
                if self._write(batch):
                    backoff_s = 0.0
                else:
                    if stopping:
                        return  # stop() counts what is left
                    backoff_s = min(self.max_backoff_s, max(0.1, backoff_s * 2))
                    pause.wait(backoff_s)
                    continue
            elif stopping:
                return
            self._maybe_cleanup()

    def _write(self, batch: list[tuple[datetime, Any]]) -> bool:
        records: list[ForecastRecord] = []
        bad = 0
        for issued_at, forecast in batch:
            try:
                records.append(
                    record_from_forecast(forecast, issued_at=issued_at, model_id=self.model_id)
                )
            except Exception:
                bad += 1
        try:
            with self.database.session() as session:
                insert_forecasts(session, records=records)
        except Exception as exc:
            self.write_failures_total += 1
            if self.database_ok:
                log.warning("forecast log: database write failed, will retry: %s", exc)
            self.database_ok = False
            return False
        if not self.database_ok:
            log.info("forecast log: database back, writing again")
        with self._cond:
            # Before the buffer empties: flush() returns on an empty buffer, and whoever it
            # returns to must see the database as up.
            self.database_ok = True
            if self._discarded:
                self.dropped_total -= len(batch)  # stop() had already counted them as lost
            else:
                for _ in batch:
                    self._buffer.popleft()
            self.written_total += len(records)
            self.dropped_total += bad
        return True

    def _maybe_cleanup(self) -> None:
        now_s = self.clock().timestamp()
        if now_s < self._next_cleanup:
            return
        self._next_cleanup = now_s + self.cleanup_interval_s
        try:
            self.cleanup()
        except Exception as exc:
            log.warning("forecast log: retention cleanup failed: %s", exc)
            self._next_cleanup = now_s + min(self.cleanup_interval_s, 30.0)

    def cleanup(self) -> int:
        """Delete entries issued more than ``retention_s`` ago; returns how many."""
        cutoff = self.clock() - timedelta(seconds=self.retention_s)
        with self.database.session() as session:
            deleted = delete_forecasts_before(session, cutoff=cutoff)
        self.deleted_total += deleted
        return deleted


class ForecastLogCollector(Collector):
    """Prometheus view of one writer (register it in the app's registry)."""

    def __init__(self, writer: ForecastLogWriter) -> None:
        self.writer = writer

    def collect(self) -> Iterator[Metric]:
        """Counters of written, dropped and failed entries, and the backlog."""
        w = self.writer
        yield CounterMetricFamily(
            "vts_forecast_log_written",
            "Forecasts written to the forecast log.",
            value=w.written_total,
        )
        yield CounterMetricFamily(
            "vts_forecast_log_dropped",
            "Forecasts that never reached the log (buffer full, or unwritten at shutdown).",
            value=w.dropped_total,
        )
        yield CounterMetricFamily(
            "vts_forecast_log_write_failures",
            "Failed forecast-log write attempts (retried).",
            value=w.write_failures_total,
        )
        yield GaugeMetricFamily(
            "vts_forecast_log_pending",
            "Forecasts buffered for the log, not yet written.",
            value=w.pending,
        )
        yield GaugeMetricFamily(
            "vts_forecast_log_database_up",
            "1 when the last forecast-log write succeeded.",
            value=1.0 if w.database_ok else 0.0,
        )
