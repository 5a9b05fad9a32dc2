"""``GET /v1/vessels/{mmsi}/forecasts``: what the service predicted for a vessel, for replay.

Answers the logged forecasts whose origin (the vessel's report time they started from) lies in
``[since, until)``, oldest first, at most ``limit``. Entries appear once the log writer has
flushed them (within about a second); 503 with ``Retry-After`` while the database is down.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request
from pydantic import BaseModel, Field
from sqlalchemy.exc import SQLAlchemyError

from service.api.times import query_time_utc, rfc3339
from service.db.models import ForecastLogEntry
from service.db.repository import forecasts_for_vessel

router = APIRouter(prefix="/v1/vessels", tags=["forecast log"])

MAX_LIMIT = 1000


class LoggedOrigin(BaseModel):
    """The fix a forecast started from."""

    timestamp: str
    """RFC 3339 UTC."""
    lat: float
    lon: float


class LoggedPoint(BaseModel):
    """One forecast hour as served."""

    horizon_h: int
    timestamp: str
    lat: float
    lon: float
    radius90_km: float | None = None
    """As served (None for entries logged before radii existed)."""


class LoggedForecast(BaseModel):
    """A forecast as it was served, with when it was issued (server clock)."""

    issued_at: str
    """RFC 3339 UTC, server clock."""
    method: str
    model_version: str | None
    origin: LoggedOrigin
    points: list[LoggedPoint]
    history_h: float


class ForecastLogPage(BaseModel):
    """The answer of the forecast-log query."""

    mmsi: int
    since: str
    until: str | None
    forecasts: list[LoggedForecast]
    truncated: bool = Field(description="True when more entries match than `limit`")


def _entry(e: ForecastLogEntry) -> LoggedForecast:
    return LoggedForecast(
        issued_at=rfc3339(e.issued_at),
        method=e.method,
        model_version=e.model_version,
        origin=LoggedOrigin(timestamp=rfc3339(e.origin_time), lat=e.origin_lat, lon=e.origin_lon),
        points=[LoggedPoint.model_validate(p) for p in e.points],
        history_h=e.history_h,
    )


@router.get(
    "/{mmsi}/forecasts",
    response_model=ForecastLogPage,
    responses={503: {"description": "database unavailable; retry after Retry-After seconds"}},
)
def vessel_forecast_log(
    request: Request,
    mmsi: Annotated[int, Path(ge=0, le=999_999_999, description="MMSI")],
    since: Annotated[datetime, Query(description="earliest origin time, RFC 3339")],
    until: Annotated[datetime | None, Query(description="origin times before this")] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = 100,
) -> ForecastLogPage:
    """Logged forecasts of one vessel by origin time (runs in the thread pool: sync database)."""
    operations = request.app.state.operations
    database = operations.database
    retry = {"Retry-After": str(operations.settings.retry_after_s)}
    if database is None:
        raise HTTPException(503, "database unavailable", headers=retry)
    since_utc = query_time_utc(since, "since")
    until_utc = None if until is None else query_time_utc(until, "until")
    try:
        with database.session() as session:
            rows = forecasts_for_vessel(
                session, mmsi=mmsi, since=since_utc, until=until_utc, limit=limit + 1
            )
            entries = [_entry(e) for e in rows[:limit]]
    except SQLAlchemyError:
        raise HTTPException(503, "database unavailable", headers=retry) from None
    return ForecastLogPage(
        mmsi=mmsi,
        since=rfc3339(since_utc),
        until=None if until_utc is None else rfc3339(until_utc),
        forecasts=entries,
        truncated=len(rows) > limit,
    )
