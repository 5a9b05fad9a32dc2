"""Hand-built position reports for API tests."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

T0 = datetime(2020, 6, 30, 0, 0, tzinfo=UTC)


def steaming_north(n: int, mmsi: int, t0: datetime = T0) -> list[dict[str, object]]:
    """``n`` reports of a vessel steaming north at about 10 kn, one every 10 minutes from ``t0``."""
    return [
        {
            "mmsi": mmsi,
            "timestamp": (t0 + timedelta(minutes=10 * i)).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "lat": 40.0 + i * 0.0278,
            "lon": -74.0,
        }
        for i in range(n)
    ]
