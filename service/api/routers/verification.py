"""``GET /v1/verification``: how the served forecasts came true, by method and horizon.

Aggregates the scores of :mod:`service.verification` over the forecasts *issued* (server clock)
in ``[since, until)``, in SQL, so the answer is the same after a restart and from every replica.
The constant-velocity forecast from the same origins is reported as its own method,
``constant-velocity-reference``. 503 with ``Retry-After`` while the database is down.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request
from pydantic import BaseModel, Field
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool

from service.api.times import query_time_utc, rfc3339
from service.verification import default_until, verification_summary

router = APIRouter(prefix="/v1/verification", tags=["verification"])


class HorizonVerification(BaseModel):
    """Scores of one method at one horizon."""

    n: int = Field(description="Forecast points scored.")
    rmse_km: float
    mae_km: float
    coverage90: float | None = Field(
        description="Share of points whose true position fell within radius90_km (null for "
        "the reference, which has no radius)."
    )


class HorizonRecalibration(BaseModel):
    """The live recalibration of one horizon's radius90_km."""

    multiplier: float = Field(description="Factor new forecasts' sidecar radii are served with.")
    points: int = Field(description="Most recent verified points it was computed from.")
    sidecar_coverage: float | None = Field(
        description="Share of those points within the sidecar's own (unscaled) radius."
    )


class RecalibrationOut(BaseModel):
    """The live recalibration of radius90_km on these waters (service.recalibration)."""

    enabled: bool
    window: int = Field(description="Most recent verified points per horizon it reads.")
    by_horizon: dict[str, HorizonRecalibration] = Field(description='{"<horizon_h>": {...}}')


class VerificationOut(BaseModel):
    """Scores of the forecasts issued in ``[since, until)``."""

    since: str
    until: str
    by_method: dict[str, dict[str, HorizonVerification]] = Field(
        description='{"<method>": {"<horizon_h>": {...}}}; constant-velocity-reference is '
        "constant velocity from the same origins."
    )
    radius_recalibration: RecalibrationOut | None = Field(
        default=None,
        description="The multipliers the served model's radius90_km is scaled by now, as this "
        "replica last read them (null without a model).",
    )


@router.get(
    "",
    response_model=VerificationOut,
    responses={503: {"description": "database unavailable; retry after Retry-After seconds"}},
)
async def get_verification(
    request: Request,
    since: Annotated[datetime, Query(description="earliest issue time (server clock), RFC 3339")],
    until: Annotated[
        datetime | None, Query(description="issued before this (default: now), RFC 3339")
    ] = None,
) -> VerificationOut:
    """Error (RMSE, MAE) and radius90_km coverage of the logged forecasts, by method and
    horizon, scored against the reports that came after them."""
    operations = request.app.state.operations
    database = operations.database
    retry = {"Retry-After": str(operations.settings.retry_after_s)}
    if database is None:
        raise HTTPException(503, "database unavailable", headers=retry)
    since_utc = query_time_utc(since, "since")
    until_utc = default_until() if until is None else query_time_utc(until, "until")
    try:
        summary = await run_in_threadpool(
            verification_summary, database, since=since_utc, until=until_utc
        )
    except SQLAlchemyError:
        raise HTTPException(503, "database unavailable", headers=retry) from None
    return VerificationOut(
        since=rfc3339(since_utc),
        until=rfc3339(until_utc),
        by_method={
            method: {
                h: HorizonVerification(
                    n=s.n, rmse_km=s.rmse_km, mae_km=s.mae_km, coverage90=s.coverage90
                )
                for h, s in horizons.items()
            }
            for method, horizons in summary.items()
        },
        radius_recalibration=(
            None
            if operations.recalibration is None or operations.recalibration.model_id is None
            else RecalibrationOut.model_validate(operations.recalibration.state())
        ),
    )
