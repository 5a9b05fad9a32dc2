"""Everything one service process holds open, built and closed by the app's lifespan.

:func:`open_resources` is the one place resources come to life: the window store (Redis when
``VTS_REDIS_URL`` is set, else in-process), the ONNX policy (or the reason it is not loaded), the
metrics registry, a background task that keeps the tracked-vessel gauge fresh and one that
probes the event loop's lag (``vts_event_loop_lag_seconds``, :func:`probe_loop_lag`).
Everything that needs closing is registered on ``resources.stack`` (an
:class:`contextlib.AsyncExitStack`), so an extension adds its own resource with ``await
resources.stack.enter_async_context(...)`` and it is closed in reverse order on shutdown.

Hooks for extensions (persistence, API keys):

- ``forecast_sink``: every served forecast batch is handed to ``forecast_sink.submit(forecasts)``
  (a list of the API's forecast objects as dicts, see :class:`service.api.schemas.ForecastOut`);
  the default drops them. A sink must not
  block or raise.
- ``readiness_checks``: async callables returning ``(name, ok)``; ``/readyz`` runs them all.
- ``report_listeners``: called with ``{mmsi: time of its latest stored report}`` for every
  ingest request's stored reports (the live verification queues those vessels); must not block
  or raise.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping, Sequence
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from redis.exceptions import RedisClusterException, RedisError

from service.background import stop_background
from service.config import Settings
from service.errors import ModelError, StoreUnavailableError
from service.forecast_batcher import ForecastBatcher
from service.forecast_cache import ForecastCache, backend_for
from service.metrics import Metrics
from service.predictor import OnnxPolicy
from service.window_store import (
    InProcessWindowStore,
    RedisWindowStore,
    WindowPolicy,
    WindowStore,
)

log = logging.getLogger("vts.resources")

#: A readiness check: an async callable answering ``(name, ok)``; it should not raise.
ReadinessCheck = Callable[[], Awaitable[tuple[str, bool]]]
#: Seconds between refreshes of the ``vts_vessels_tracked`` gauge.
GAUGE_REFRESH_S = 5.0
#: Seconds between the event-loop lag probe's timers (``vts_event_loop_lag_seconds``).
LAG_PROBE_S = 0.05


class ForecastSink(Protocol):
    """Receives every served forecast (e.g. the forecast log)."""

    def submit(self, forecasts: Sequence[Any]) -> None:
        """Take the forecasts of one request; must neither block nor raise."""
        ...


class NullForecastSink:
    """The default sink: forecasts are not recorded."""

    def submit(self, forecasts: Sequence[Any]) -> None:
        """Drop the forecasts."""


@dataclass
class Resources:
    """The process's resources (``app.state.resources``)."""

    settings: Settings
    store: WindowStore
    metrics: Metrics
    policy: OnnxPolicy | None
    """The loaded model, or None: forecasts then come from the named fallbacks."""
    model_error: str | None
    """Why the model is not loaded (None when it is)."""
    stack: AsyncExitStack
    forecast_batcher: ForecastBatcher = field(default_factory=ForecastBatcher)
    """Coalesces concurrent single-vessel forecasts into one rollout."""
    forecast_cache: ForecastCache | None = None
    """Forecasts cached per window generation beside the store (:mod:`service.forecast_cache`)."""
    forecast_sink: ForecastSink = field(default_factory=NullForecastSink)
    readiness_checks: list[ReadinessCheck] = field(default_factory=list)
    report_listeners: list[Callable[[Mapping[int, float]], None]] = field(default_factory=list)
    started_s: float = field(default_factory=time.time)

    def cache_for(self, store: WindowStore) -> ForecastCache:
        """The forecast cache of ``store``: the process's own for its store, else (a store swapped
        in through ``dependency_overrides``) one built for it."""
        if self.forecast_cache is not None and store is self.store:
            return self.forecast_cache
        scale = self.forecast_cache.radius_multiplier if self.forecast_cache is not None else None
        return ForecastCache(backend_for(store), metrics=self.metrics, radius_multiplier=scale)


def window_policy(settings: Settings) -> WindowPolicy:
    """The window rules from the settings."""
    return WindowPolicy(
        window_s=settings.window_s,
        resolution_s=settings.window_resolution_s,
        ttl_s=settings.vessel_ttl_s,
    )


def redis_url_problem(settings: Settings) -> str | None:
    """Why ``VTS_REDIS_URL`` (with ``VTS_REDIS_CLUSTER``) cannot make a Redis client, in one
    line for the commands to refuse with (the URL itself is not repeated: it may hold a
    password); None when it can, or when no Redis is set. Nothing is connected."""
    if not settings.redis_url:
        return None
    try:
        build_store(settings)
    except (ValueError, RedisError, RedisClusterException) as exc:
        kind = "a Redis Cluster node" if settings.redis_cluster else "a Redis server"
        return f"VTS_REDIS_URL cannot name {kind}: {exc}"
    return None


def build_store(settings: Settings) -> WindowStore:
    """Redis when ``redis_url`` is set, else the in-process store."""
    policy = window_policy(settings)
    if settings.redis_url:
        return RedisWindowStore.from_url(
            settings.redis_url,
            prefix=settings.redis_key_prefix,
            policy=policy,
            cluster=settings.redis_cluster,
        )
    return InProcessWindowStore(policy)


def batch_threads(settings: Settings) -> int:
    """ONNX Runtime threads of the batch session: the setting, or (0) the CPUs this process may
    use, at most 4, never fewer than the single-forecast session's."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux; elsewhere all CPUs
    cpus = len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)
    wanted = settings.onnx_batch_threads or min(4, cpus)
    return max(wanted, settings.onnx_threads)


def load_policy(settings: Settings) -> tuple[OnnxPolicy | None, str | None]:
    """The ONNX policy, or None and the reason (a missing or corrupt model is not fatal)."""
    try:
        policy = OnnxPolicy(
            settings.model_path,
            threads=settings.onnx_threads,
            batch_threads=batch_threads(settings),
        )
    except ModelError as exc:
        log.warning("model not loaded, serving fallbacks only: %s", exc)
        return None, str(exc)
    log.info("model %s loaded from %s", policy.version, settings.model_path)
    if policy.traffic_map is not None:
        log.info("traffic map %r loaded beside the model", policy.traffic_map)
    return policy, None


async def refresh_vessel_gauge(resources: Resources) -> None:
    """Set ``vts_vessels_tracked`` from the store (a store outage leaves the last value)."""
    with contextlib.suppress(StoreUnavailableError):
        count = await resources.store.vessel_count(now_s=time.time())
        resources.metrics.vessels_tracked.set(count)


async def _gauge_loop(resources: Resources, stopping: asyncio.Event) -> None:
    while not stopping.is_set():
        await refresh_vessel_gauge(resources)
        await asyncio.sleep(GAUGE_REFRESH_S)


async def probe_loop_lag(
    metrics: Metrics, stopping: asyncio.Event, interval_s: float = LAG_PROBE_S
) -> None:
    """Until ``stopping``: sleep ``interval_s``, then observe how much later than due the loop
    woke (``vts_event_loop_lag_seconds``). A timer falls due at a moment unrelated to the work,
    so the lateness samples what a request arriving at a random moment waits for the loop."""
    loop = asyncio.get_running_loop()
    while not stopping.is_set():
        due = loop.time() + interval_s
        await asyncio.sleep(interval_s)
        metrics.event_loop_lag.observe(max(0.0, loop.time() - due))


@asynccontextmanager
async def open_resources(settings: Settings) -> AsyncIterator[Resources]:
    """Build every resource; close them all (in reverse order) when the block ends."""
    async with AsyncExitStack() as stack:
        store = build_store(settings)
        stack.push_async_callback(store.aclose)
        policy, model_error = load_policy(settings)
        metrics = Metrics()
        metrics.model_loaded.set(1 if policy is not None else 0)
        cache = ForecastCache(backend_for(store), metrics=metrics)
        # Closed before the store: the cache's write-backs still in flight land first.
        stack.push_async_callback(cache.drain)
        resources = Resources(
            settings=settings,
            store=store,
            metrics=metrics,
            policy=policy,
            model_error=model_error,
            stack=stack,
            forecast_batcher=ForecastBatcher(
                observe_batch_size=metrics.forecast_batch_size.observe
            ),
            forecast_cache=cache,
        )

        async def store_ready() -> tuple[str, bool]:
            try:
                await store.ping()
            except StoreUnavailableError:
                return "store", False
            return "store", True

        async def model_ready() -> tuple[str, bool]:
            return "model", resources.policy is not None

        resources.readiness_checks.extend([store_ready, model_ready])
        stopping = asyncio.Event()
        task = asyncio.create_task(_gauge_loop(resources, stopping), name="vts-vessel-gauge")
        lag = asyncio.create_task(probe_loop_lag(metrics, stopping), name="vts-loop-lag")

        async def stop_task() -> None:
            stopping.set()
            await stop_background(task)
            await stop_background(lag)

        stack.push_async_callback(stop_task)
        yield resources
