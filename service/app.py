"""The FastAPI application: ``create_app`` builds it, its lifespan owns every resource.

``vts serve`` runs ``uvicorn service.app:create_app --factory`` (one worker per process; scale by
replicas). The app reads its settings once, opens the resources (:mod:`service.resources`) on
start-up and closes them on shutdown; routers under :mod:`service.api.routers` reach them through
the ``Annotated`` dependencies of :mod:`service.api.deps`.

Cross-cutting behaviour lives here: the request-body size limit (413), the 503 + ``Retry-After``
answer when the store is down, and one structured log line plus latency metrics per request
(route template, method, status, duration; never payloads).
"""

from __future__ import annotations

import atexit
import gc
import json
import logging
import logging.handlers
import queue
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata

from fastapi import FastAPI, HTTPException, Request, status
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.routers import forecasts, health, positions, vessels
from service.config import Settings, get_settings
from service.errors import StoreUnavailableError
from service.metrics import worker_exited
from service.operations import Operations
from service.resources import Resources, open_resources

request_log = logging.getLogger("vts.request")


def service_version() -> str:
    """The installed package's version (``0.0.0`` when running from an uninstalled tree)."""
    try:
        return metadata.version("vts-forecast")
    except metadata.PackageNotFoundError:
        return "0.0.0"


class BodyLimitMiddleware:
    """Answer 413 to a request body over ``max_bytes`` (declared or streamed) before parsing it."""

    def __init__(self, app: ASGIApp, *, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    def _too_large(self) -> HTTPException:
        return HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"request body over the limit of {self.max_bytes} bytes",
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    response = JSONResponse(
                        {"detail": self._too_large().detail},
                        status_code=status.HTTP_413_CONTENT_TOO_LARGE,
                    )
                    await response(scope, receive, send)
                    return
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise self._too_large()
            return message

        await self.app(scope, limited_receive, send)


class RequestLogMiddleware:
    """One JSON log line and the latency metrics per request, labelled by route template."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status_code = 500

        async def send_status(message: Message) -> None:
            nonlocal status_code
            if message["type"] == "http.response.start":
                status_code = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            duration_s = time.perf_counter() - start
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            method = str(scope.get("method", ""))
            resources: Resources | None = getattr(scope["app"].state, "resources", None)
            if resources is not None:
                m = resources.metrics
                m.request_duration.labels(route, method).observe(duration_s)
                m.requests.labels(route, method, str(status_code)).inc()
            if request_log.isEnabledFor(logging.INFO):
                request_log.info(
                    json.dumps(
                        {
                            "event": "request",
                            "method": method,
                            "route": route,
                            "status": status_code,
                            "duration_ms": round(duration_s * 1000.0, 3),
                        }
                    )
                )


def configure_logging(level: str) -> None:
    """One-line records on stderr for the ``vts`` loggers (uvicorn's log config is off).

    Records go through a queue to a writer thread, so a slow stderr never stalls the event loop.
    """
    logger = logging.getLogger("vts")
    logger.setLevel(level.upper())
    if logger.handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    listener = logging.handlers.QueueListener(records, handler)
    listener.start()
    atexit.register(listener.stop)
    logger.addHandler(logging.handlers.QueueHandler(records))
    logger.propagate = False


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service app for ``settings`` (default: the ``VTS_*`` environment)."""
    settings = settings or get_settings()
    configure_logging(settings.log_level)
    operations = Operations(settings)  # database, model registry, forecast log, API keys

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async with open_resources(settings) as resources:
            await operations.start(resources)
            app.state.resources = resources
            gc.freeze()  # start-up objects leave the collector's scans (shorter GC pauses)
            try:
                yield
            finally:
                del app.state.resources
                worker_exited()

    app = FastAPI(
        title="VTS vessel-trajectory forecasts",
        version=service_version(),
        description="AIS position reports in, 1-4 h vessel forecasts out (CNN-PPO actor, ONNX "
        "Runtime; named kinematic fallbacks). Times RFC 3339 UTC, positions WGS84 deg, speeds kn.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.exception_handler(StoreUnavailableError)
    async def store_unavailable(request: Request, exc: StoreUnavailableError) -> JSONResponse:
        resources: Resources | None = getattr(request.app.state, "resources", None)
        if resources is not None:
            resources.metrics.store_unavailable.inc()
        return JSONResponse(
            {"detail": "the window store is unavailable; nothing was stored, retry later"},
            status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
            headers={"Retry-After": str(settings.retry_after_s)},
        )

    for router in (positions.router, vessels.router, forecasts.router, health.router):
        app.include_router(router)
    operations.install(app)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"]
        )
    app.add_middleware(RequestLogMiddleware)
    return app
