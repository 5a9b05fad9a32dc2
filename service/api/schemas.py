"""Request and response bodies of the public API (v1); see ``shared/DESIGN.md``.

Times are RFC 3339 UTC strings, positions WGS84 degrees, speeds knots. The report schema checks
types only; the domain rules (sentinels, ranges, limits) live in ``service.report_validation`` so
that one report and a batch of them get the same reasons.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from service.core.ais import MAX_HORIZON_H, MMSI_MAX, MMSI_MIN
from service.forecasting import Forecast
from service.report_validation import format_timestamp


class PositionReport(BaseModel):
    """One AIS position report."""

    model_config = ConfigDict(
        extra="ignore",
        json_schema_extra={
            "examples": [
                {
                    "mmsi": 367000001,
                    "timestamp": "2020-06-30T02:07:55Z",
                    "lat": 40.6,
                    "lon": -74.05,
                    "sog": 11.5,
                    "cog": 212.4,
                    "heading": 211,
                    "vessel_type": 70,
                    "nav_status": 0,
                }
            ]
        },
    )

    mmsi: int = Field(description="Nine-digit MMSI.")
    timestamp: datetime = Field(
        description="RFC 3339 with a UTC offset, e.g. 2020-06-30T02:07:55Z."
    )
    lat: float = Field(description="Latitude, deg, [-90, 90]; 91 (not available) is rejected.")
    lon: float = Field(description="Longitude, deg, [-180, 180]; 181 (not available) is rejected.")
    sog: float | None = Field(
        default=None, description="Speed over ground, kn, [0, 30]; 102.3 means not available."
    )
    cog: float | None = Field(
        default=None, description="Course over ground, deg, [0, 360); 360 means not available."
    )
    heading: float | None = Field(
        default=None, description="True heading, whole deg, [0, 359]; 511 means not available."
    )
    vessel_type: int | None = Field(default=None, description="Ship-and-cargo type code.")
    nav_status: int | None = Field(default=None, description="Navigational status, 0-15.")


class PositionBatch(BaseModel):
    """Up to ``max_batch_reports`` (10,000) reports; each is accepted or rejected on its own."""

    reports: list[PositionReport]


class PositionAccepted(BaseModel):
    """The answer to one accepted report."""

    mmsi: int
    accepted: bool = True
    result: str = Field(description="stored, duplicate (already held) or superseded (thinned).")


class RejectedReport(BaseModel):
    """Why one report of a batch was not accepted."""

    index: int = Field(description="Position of the report in the batch, from 0.")
    error: str


class BatchResult(BaseModel):
    """The answer to a batch: how many were accepted, and why the others were not."""

    accepted: int
    rejected: list[RejectedReport]


class Origin(BaseModel):
    """The vessel's latest accepted fix."""

    timestamp: str
    lat: float
    lon: float


class ForecastPointOut(BaseModel):
    """A forecast position ``horizon_h`` hours after the origin."""

    horizon_h: int
    timestamp: str
    lat: float
    lon: float
    radius90_km: float = Field(
        description="Distance (km) from the point within which the true position falls with "
        "90 % probability, for this horizon, method and the vessel's situation."
    )


class ForecastOut(BaseModel):
    """A vessel's forecast; ``method`` names the model or the fallback that produced it."""

    mmsi: int
    method: str = Field(description="cnn-ppo, constant-velocity, dead-reckoning or stay-put.")
    model_version: str | None
    origin: Origin
    points: list[ForecastPointOut]
    history_h: int = Field(description="Whole hours of continuous track behind the origin.")

    @classmethod
    def of(cls, forecast: Forecast) -> ForecastOut:
        """The API form of a computed forecast (validated; see :func:`forecast_body`)."""
        return cls.model_validate(forecast_body(forecast))


def forecast_body(forecast: Forecast) -> dict[str, Any]:
    """The JSON object of :class:`ForecastOut` for a computed forecast, built directly.

    The hot paths answer with these dicts (one json.dumps per response) instead of building and
    re-validating pydantic models; ``tests/service`` checks they validate as ForecastOut.
    """
    return {
        "mmsi": forecast.mmsi,
        "method": forecast.method.value,
        "model_version": forecast.model_version,
        "origin": {
            "timestamp": format_timestamp(forecast.origin_t_s),
            "lat": forecast.origin_lat_deg,
            "lon": forecast.origin_lon_deg,
        },
        "points": [
            {
                "horizon_h": p.horizon_h,
                "timestamp": format_timestamp(p.t_s),
                "lat": p.lat_deg,
                "lon": p.lon_deg,
                "radius90_km": p.radius90_km,
            }
            for p in forecast.points
        ],
        "history_h": forecast.history_h,
    }


Horizon = Annotated[int, Field(ge=1, le=MAX_HORIZON_H, description="Hours ahead, 1-4.")]


class ForecastRequest(BaseModel):
    """Forecasts for several vessels at once (batched ONNX calls)."""

    model_config = ConfigDict(extra="forbid")

    mmsis: list[Annotated[int, Field(ge=MMSI_MIN, le=MMSI_MAX)]] = Field(
        max_length=10_000, description="Nine-digit MMSIs to forecast (at most 10,000)."
    )
    horizon_h: Horizon = MAX_HORIZON_H


class ForecastBatch(BaseModel):
    """Forecasts of the known vessels; ``missing`` lists the MMSIs with no window."""

    forecasts: list[ForecastOut]
    missing: list[int]


class TrackPoint(BaseModel):
    """One stored fix (null where the report had no value)."""

    timestamp: str
    lat: float
    lon: float
    sog: float | None
    cog: float | None
    heading: int | None


class TrackOut(BaseModel):
    """The stored window of a vessel, oldest first (the latest fix of each window slot)."""

    mmsi: int
    vessel_type: int | None
    nav_status: int | None
    points: list[TrackPoint]


class ReadinessOut(BaseModel):
    """Readiness: every check, and why the model is not ready when it is not."""

    ready: bool
    checks: dict[str, bool]
    model_version: str | None
    model_error: str | None


class Liveness(BaseModel):
    """Liveness: the process answers."""

    status: str = "ok"
