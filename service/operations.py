"""What operations adds to the app: database, model registry, forecast log, API keys, CORS.

``create_app`` builds one :class:`Operations` and calls :meth:`Operations.install` (middleware and
routes must exist before the app starts); the lifespan calls :meth:`Operations.start` after the
model is loaded and :meth:`Operations.stop` at shutdown.

Start-up: the database is migrated to Alembic head (or the service refuses to start with a
``SchemaError``); the loaded model is recorded in the registry after its ONNX file's hash is
checked against its sidecar (``ModelError`` on a mismatch); the forecast-log writer starts; the
API-key table is read. While running, the database may go away: forecasts are still served, the
log buffers and catches up (or counts what it dropped), keys keep their last known state, and the
``database`` readiness check reports it.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from prometheus_client import REGISTRY, CollectorRegistry

from service.auth import ApiKeyMiddleware, KeyGuard, KeySnapshot, load_snapshot
from service.config import Settings
from service.db.engine import Database
from service.db.forecast_log import ForecastLogCollector, ForecastLogWriter
from service.db.migrate import open_database
from service.db.repository import record_model_load
from service.errors import DatabaseUnavailableError
from service.model_card import ModelCard

log = logging.getLogger(__name__)

#: Seconds a readiness probe waits for the database before calling it down.
READINESS_TIMEOUT_S = 2.0


class Operations:
    """Owns the database, the forecast-log writer and the key guard of one app."""

    def __init__(self, settings: Settings, *, registry: CollectorRegistry | None = None) -> None:
        self.settings = settings
        self.registry = registry if registry is not None else REGISTRY
        self.database: Database | None = None
        self.writer: ForecastLogWriter | None = None
        self.model_id: int | None = None
        self.guard = KeyGuard(self._load_keys, refresh_s=5.0)
        self._collector: ForecastLogCollector | None = None

    # -- wiring (create_app) -----------------------------------------------------------------

    def install(self, app: FastAPI) -> None:
        """Add the key middleware, CORS (only if origins are configured), the forecast-log
        route and a last-resort error handler that never shows a stack trace."""
        from service.api import forecast_log

        app.state.operations = self
        app.include_router(forecast_log.router)
        if self.settings.cors_origins:
            app.add_middleware(
                CORSMiddleware,
                allow_origins=self.settings.cors_origins,
                allow_methods=["GET", "POST"],
                allow_headers=["Content-Type", "X-API-Key"],
                max_age=600,
            )
        app.add_middleware(
            ApiKeyMiddleware,
            guard=self.guard,
            metrics_require_key=self.settings.metrics_require_key,
        )
        app.add_exception_handler(Exception, _internal_error)

    # -- lifespan ----------------------------------------------------------------------------

    async def start(self, *, model_path: Path | None, card: ModelCard | None) -> None:
        """Migrate, record the model, start the log writer, read the keys (see module doc)."""
        self.database = await asyncio.to_thread(open_database, self.settings.database_url)
        if model_path is not None and card is not None:
            self.model_id = await asyncio.to_thread(self._record_model, model_path, card)
        self.writer = ForecastLogWriter(
            self.database,
            retention_s=self.settings.forecast_log_retention_s,
            model_id=self.model_id,
        )
        self.writer.start()
        self._collector = ForecastLogCollector(self.writer)
        self.registry.register(self._collector)
        await asyncio.to_thread(self.guard.prime)

    def _record_model(self, model_path: Path, card: ModelCard) -> int:
        assert self.database is not None
        with self.database.session() as session:
            record = record_model_load(
                session, onnx_path=model_path, card=card, now=datetime.now(UTC)
            )
            log.info(
                "model registry: %s %s sha256=%s (id %d, load %d)",
                record.name,
                record.version,
                record.onnx_sha256[:12],
                record.id,
                record.load_count,
            )
            return record.id

    async def stop(self) -> None:
        """Flush the log (bounded wait), unregister its metrics, close the database."""
        if self.writer is not None:
            await asyncio.to_thread(self.writer.stop, timeout_s=5.0)
        if self._collector is not None:
            self.registry.unregister(self._collector)
            self._collector = None
        if self.database is not None:
            self.database.dispose()

    # -- hooks -------------------------------------------------------------------------------

    def submit(self, forecasts: Any) -> None:
        """The app's ``forecast_sink``: hand served forecasts to the log writer (never blocks)."""
        if self.writer is not None:
            self.writer.submit(forecasts)

    async def database_ready(self) -> tuple[str, bool]:
        """Readiness check: the database answers a trivial query within a short timeout."""
        if self.database is None:
            return ("database", False)
        try:
            ok = await asyncio.wait_for(
                asyncio.to_thread(self.database.ping), timeout=READINESS_TIMEOUT_S
            )
        except TimeoutError:
            ok = False
        return ("database", ok)

    def _load_keys(self) -> KeySnapshot:
        if self.database is None:
            raise DatabaseUnavailableError("the database is not open yet")
        return load_snapshot(self.database)


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """500 with a fixed body; the traceback goes to the log, never to the client."""
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal server error"}, status_code=500)
