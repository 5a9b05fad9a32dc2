"""Query and response times of the API routers: RFC 3339 UTC out, naive datetimes read as UTC."""

from __future__ import annotations

from datetime import UTC, datetime

from fastapi import HTTPException, status


def rfc3339(value: datetime) -> str:
    """``value`` in UTC as ``2020-06-30T02:07:55Z`` (whole seconds)."""
    utc = value.astimezone(UTC)
    return f"{utc.year:04d}" + utc.strftime("-%m-%dT%H:%M:%SZ")  # %Y does not pad year 1


def aware(value: datetime) -> datetime:
    """``value`` itself when it has a time zone, else the same wall time in UTC."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def query_time_utc(value: datetime, name: str) -> datetime:
    """A query parameter's time in UTC (naive: taken as UTC); a clear 422 when it lies outside
    the years 1-9999 once in UTC (``0001-01-01T00:00:00+01:00``), which the database cannot
    hold, instead of a database error."""
    try:
        return aware(value).astimezone(UTC)
    except OverflowError:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"{name} {value.isoformat()} is outside the years 1-9999 in UTC",
        ) from None
