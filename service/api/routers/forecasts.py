"""``/v1/forecasts``: many vessels' forecasts; cached ones reused, the rest rolled out together."""

from __future__ import annotations

import time

from fastapi import APIRouter, Response

from service.api.deps import PredictorDep, ResourcesDep, StoreDep
from service.api.schemas import ForecastBatch, ForecastRequest
from service.forecast_cache import batch_body

router = APIRouter(prefix="/v1/forecasts", tags=["forecasts"])


@router.post("", response_model=ForecastBatch)
async def post_forecasts(
    body: ForecastRequest, store: StoreDep, policy: PredictorDep, resources: ResourcesDep
) -> Response:
    """Forecasts for every known vessel of ``mmsis``; unknown ones are listed in ``missing``.

    Forecasts cached for the vessels' current windows are reused; all the others with the
    model's history are rolled out together (one ONNX call per step, on a worker thread for
    large batches, so the event loop keeps serving).
    """
    start = time.perf_counter()
    metrics = resources.metrics
    wanted = list(dict.fromkeys(body.mmsis))
    answers = await resources.cache_for(store).forecasts(
        [(m, body.horizon_h) for m in wanted],
        policy=policy,
        sink=resources.forecast_sink,
        observe_inference_s=metrics.inference_duration.observe,
        in_thread=True,
    )
    served = [a for a in answers if a is not None]
    missing = [m for m, a in zip(wanted, answers, strict=True) if a is None]
    content = batch_body(served, missing)
    metrics.forecast_duration.labels("batch").observe(time.perf_counter() - start)
    return Response(content, media_type="application/json")
