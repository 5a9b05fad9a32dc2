"""Liveness, readiness and the Prometheus scrape endpoint."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Response, status
from fastapi.responses import JSONResponse

from service.api.deps import MetricsDep, ResourcesDep
from service.api.schemas import Liveness, ReadinessOut
from service.metrics import CONTENT_TYPE
from service.resources import refresh_vessel_gauge

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Liveness)
async def healthz() -> Liveness:
    """The process is alive (says nothing about its dependencies)."""
    return Liveness()


@router.get(
    "/readyz",
    response_model=ReadinessOut,
    responses={503: {"model": ReadinessOut, "description": "A dependency is not ready."}},
)
async def readyz(resources: ResourcesDep) -> JSONResponse:
    """Ready when every check passes: the store, the model and any extension's checks."""
    results = await asyncio.gather(*(check() for check in resources.readiness_checks))
    checks = dict(results)
    ready = all(checks.values())
    body = ReadinessOut(
        ready=ready,
        checks=checks,
        model_version=resources.policy.version if resources.policy is not None else None,
        model_error=resources.model_error,
    )
    headers = {} if ready else {"Retry-After": str(resources.settings.retry_after_s)}
    return JSONResponse(
        body.model_dump(),
        status_code=status.HTTP_200_OK if ready else status.HTTP_503_SERVICE_UNAVAILABLE,
        headers=headers,
    )


@router.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
async def metrics_endpoint(resources: ResourcesDep, metrics: MetricsDep) -> Response:
    """Prometheus text exposition of this process's metrics."""
    await refresh_vessel_gauge(resources)
    return Response(metrics.render(), media_type=CONTENT_TYPE)
