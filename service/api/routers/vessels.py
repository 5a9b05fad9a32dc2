"""``/v1/vessels/{mmsi}``: one vessel's forecast and its stored window."""

from __future__ import annotations

import math
import time
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response, status

from service.api.deps import PredictorDep, ResourcesDep, StoreDep
from service.api.schemas import ForecastOut, TrackOut, TrackPoint
from service.core.ais import MAX_HORIZON_H, MMSI_MAX, MMSI_MIN
from service.report_validation import format_timestamp

router = APIRouter(prefix="/v1/vessels", tags=["vessels"])

Mmsi = Annotated[int, Path(ge=MMSI_MIN, le=MMSI_MAX, description="Nine-digit MMSI.")]


def _unknown(mmsi: int) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no stored window for vessel {mmsi}")


@router.get(
    "/{mmsi}/forecast",
    response_model=ForecastOut,
    responses={404: {"description": "Unknown vessel."}, 422: {"description": "Bad horizon."}},
)
async def get_forecast(
    mmsi: Mmsi,
    store: StoreDep,
    policy: PredictorDep,
    resources: ResourcesDep,
    horizon_h: Annotated[int, Query(ge=1, le=MAX_HORIZON_H, description="Hours ahead.")] = 4,
) -> Response:
    """Where the vessel will be 1..horizon_h hours after its latest fix.

    Answered from the forecast cache while the vessel's window is unchanged
    (:mod:`service.forecast_cache`); concurrent requests share one cache lookup and one rollout
    (``resources.forecast_batcher``); metrics and the sink come from the resources.
    """
    start = time.perf_counter()
    metrics = resources.metrics
    served = await resources.forecast_batcher.forecast(
        mmsi,
        cache=resources.cache_for(store),
        policy=policy,
        horizon_h=horizon_h,
        sink=resources.forecast_sink,
        observe_inference_s=metrics.inference_duration.observe,
    )
    if served is None:
        raise _unknown(mmsi)
    metrics.forecast_duration.labels("single").observe(time.perf_counter() - start)
    return Response(served.body, media_type="application/json")


def _opt(value: float) -> float | None:
    return None if math.isnan(value) else value


@router.get(
    "/{mmsi}/track", response_model=TrackOut, responses={404: {"description": "Unknown vessel."}}
)
async def get_track(mmsi: Mmsi, store: StoreDep) -> TrackOut:
    """The vessel's stored window, oldest first."""
    track = await store.window(mmsi)
    if track is None:
        raise _unknown(mmsi)
    points = [
        TrackPoint(
            timestamp=format_timestamp(t),
            lat=lat,
            lon=lon,
            sog=_opt(sog),
            cog=_opt(cog),
            heading=None if math.isnan(hdg) else int(hdg),
        )
        for t, lat, lon, sog, cog, hdg in zip(
            track.t_s.tolist(),
            track.lat_deg.tolist(),
            track.lon_deg.tolist(),
            track.sog_kn.tolist(),
            track.cog_deg.tolist(),
            track.heading_deg.tolist(),
            strict=True,
        )
    ]
    return TrackOut(
        mmsi=mmsi, vessel_type=track.vessel_type, nav_status=track.nav_status, points=points
    )
