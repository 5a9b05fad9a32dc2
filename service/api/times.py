"""Query and response times of the API routers: RFC 3339 UTC out, naive datetimes read as UTC."""

from __future__ import annotations

from datetime import UTC, datetime


def rfc3339(value: datetime) -> str:
    """``value`` in UTC as ``2020-06-30T02:07:55Z`` (whole seconds)."""
    return value.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def aware(value: datetime) -> datetime:
    """``value`` itself when it has a time zone, else the same wall time in UTC."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)
