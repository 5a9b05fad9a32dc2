"""``/v1/forecasts``: forecasts of many vessels with batched ONNX Runtime calls."""

from __future__ import annotations

import time
from collections import Counter
from typing import Final

import orjson
from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from service.api.deps import PredictorDep, ResourcesDep, StoreDep
from service.api.schemas import ForecastBatch, ForecastRequest, forecast_body
from service.forecasting import forecast_tracks

router = APIRouter(prefix="/v1/forecasts", tags=["forecasts"])

#: Batches larger than this are computed on a worker thread so the event loop keeps serving.
THREAD_MIN_VESSELS: Final = 32


@router.post("", response_model=ForecastBatch)
async def post_forecasts(
    body: ForecastRequest, store: StoreDep, policy: PredictorDep, resources: ResourcesDep
) -> Response:
    """Forecasts for every known vessel of ``mmsis``; unknown ones are listed in ``missing``.

    All vessels with the model's history are rolled out together: one ONNX call per step.
    """
    start = time.perf_counter()
    metrics, sink = resources.metrics, resources.forecast_sink
    wanted = list(dict.fromkeys(body.mmsis))
    windows = await store.windows(wanted)
    tracks = [windows[m] for m in wanted if m in windows]
    missing = [m for m in wanted if m not in windows]
    if len(tracks) > THREAD_MIN_VESSELS:
        forecasts = await run_in_threadpool(
            forecast_tracks,
            tracks=tracks,
            policy=policy,
            horizon_h=body.horizon_h,
            observe_inference_s=metrics.inference_duration.observe,
        )
    else:
        forecasts = forecast_tracks(
            tracks=tracks,
            policy=policy,
            horizon_h=body.horizon_h,
            observe_inference_s=metrics.inference_duration.observe,
        )
    out = [forecast_body(f) for f in forecasts]
    content = orjson.dumps({"forecasts": out, "missing": missing})
    for method, n in Counter(f.method.value for f in forecasts).items():
        metrics.forecasts.labels(method).inc(n)
    metrics.forecast_duration.labels("batch").observe(time.perf_counter() - start)
    if out:
        sink.submit(out)
    return Response(content, media_type="application/json")
