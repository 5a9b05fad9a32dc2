"""Request dependencies as ``Annotated`` aliases (tests swap them via ``dependency_overrides``).

They are ``async`` on purpose: FastAPI runs a plain ``def`` dependency on a worker thread, which
would cost a thread hop per dependency per request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.config import Settings
from service.forecast_batcher import ForecastBatcher
from service.metrics import Metrics
from service.predictor import OnnxPolicy
from service.resources import ForecastSink, Resources
from service.window_store import WindowStore


async def get_resources(request: Request) -> Resources:
    """The resources the lifespan opened (``app.state.resources``)."""
    resources: Resources = request.app.state.resources
    return resources


ResourcesDep = Annotated[Resources, Depends(get_resources)]


async def get_settings_dep(resources: ResourcesDep) -> Settings:
    """The settings the app was built with."""
    return resources.settings


async def get_store(resources: ResourcesDep) -> WindowStore:
    """The window store."""
    return resources.store


async def get_predictor(resources: ResourcesDep) -> OnnxPolicy | None:
    """The loaded ONNX policy, or None when serving fallbacks only."""
    return resources.policy


async def get_metrics(resources: ResourcesDep) -> Metrics:
    """The process's metrics."""
    return resources.metrics


async def get_forecast_sink(resources: ResourcesDep) -> ForecastSink:
    """Where served forecasts go (no-op unless an extension installs one)."""
    return resources.forecast_sink


async def get_forecast_batcher(resources: ResourcesDep) -> ForecastBatcher:
    """The coalescer of concurrent single-vessel forecasts."""
    return resources.forecast_batcher


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[WindowStore, Depends(get_store)]
PredictorDep = Annotated[OnnxPolicy | None, Depends(get_predictor)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ForecastSinkDep = Annotated[ForecastSink, Depends(get_forecast_sink)]
ForecastBatcherDep = Annotated[ForecastBatcher, Depends(get_forecast_batcher)]
