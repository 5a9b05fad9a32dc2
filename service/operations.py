"""What operations adds to the app: database, model registry, forecast log, API keys.

``create_app`` builds one :class:`Operations` and calls :meth:`Operations.install` (middleware and
routes must exist before the app starts); the lifespan calls :meth:`Operations.start` once the
resources are open, which registers :meth:`Operations.stop` on their exit stack.

Start-up: the database is migrated to Alembic head (or the service refuses to start with a
``SchemaError``); the loaded model is recorded in the registry after its ONNX file's hash is
checked against its sidecar (``ModelError`` on a mismatch); the forecast-log writer and the live
verification (:mod:`service.verification`) start; the API-key table is read. While running, the
database may go away: forecasts are still served, the log buffers and catches up (or counts what
it dropped), verification retries, keys keep their last known state, and the ``database``
readiness check reports it.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry
from sqlalchemy.exc import IntegrityError

from service.auth import ApiKeyMiddleware, KeyGuard, KeySnapshot, load_snapshot
from service.config import Settings
from service.core.model_card import ModelCard, sidecar_path
from service.db.engine import Database
from service.db.forecast_log import ForecastLogCollector, ForecastLogWriter
from service.db.migrate import open_database
from service.db.repository import model_with_digest, record_model_load, verify_model_file
from service.errors import DatabaseUnavailableError, ModelError
from service.recalibration import LiveRecalibration
from service.resources import Resources
from service.verification import ForecastVerifier, settle_s

log = logging.getLogger("vts.operations")

#: Seconds a readiness probe waits for the database before calling it down.
READINESS_TIMEOUT_S = 2.0
#: Seconds between reads of the live recalibration on a replica that does not verify
#: (``VTS_VERIFICATION_INTERVAL_S=0``): it serves what the verifying replicas compute.
RECALIBRATION_REFRESH_S = 5.0


class Operations:
    """Owns the database, the forecast-log writer and the key guard of one app."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.registry: CollectorRegistry | None = None
        self.database: Database | None = None
        self.writer: ForecastLogWriter | None = None
        self.verifier: ForecastVerifier | None = None
        """Live verification of the logged forecasts (:mod:`service.verification`)."""
        self.recalibration: LiveRecalibration | None = None
        """The live recalibration of ``radius90_km`` (:mod:`service.recalibration`)."""
        self.model_id: int | None = None
        self.guard = KeyGuard(self._load_keys, refresh_s=5.0)
        self._collector: ForecastLogCollector | None = None

    # -- wiring (create_app) -----------------------------------------------------------------

    def install(self, app: FastAPI) -> None:
        """Add the key middleware, the forecast-log route and a last-resort error handler that
        never shows a stack trace. Call it before the app's outer middleware (request log,
        CORS) is added, so that those also see the answers to unauthorised requests."""
        from service.api.routers import forecast_log, verification

        app.state.operations = self
        app.include_router(forecast_log.router)
        app.include_router(verification.router)
        app.add_middleware(
            ApiKeyMiddleware,
            guard=self.guard,
            metrics_require_key=self.settings.metrics_require_key,
        )
        app.add_exception_handler(Exception, _internal_error)
        _document_api_keys(app)

    # -- lifespan ----------------------------------------------------------------------------

    async def start(self, resources: Resources) -> None:
        """Migrate, record the model, start the log writer, read the keys (see module doc);
        hook into ``resources`` (sink, readiness, metrics) and register :meth:`stop` on its
        exit stack. Raises SchemaError, DatabaseUnavailableError, or ModelError for a model
        file whose hash differs from its sidecar."""
        card = await asyncio.to_thread(self._model_card, resources)
        self.database = await asyncio.to_thread(open_database, self.settings.database_url)
        resources.stack.push_async_callback(self.stop)
        if card is not None:
            self.model_id = await asyncio.to_thread(
                self._record_model, self.settings.model_path, card
            )
        self.writer = ForecastLogWriter(
            self.database,
            retention_s=self.settings.forecast_log_retention_s,
            model_id=self.model_id,
        )
        self.writer.start()
        writer = self.writer
        calibration = card.calibration if card is not None else None
        self.recalibration = LiveRecalibration(
            self.database,
            model_id=self.model_id if resources.policy is not None else None,
            calibrated_methods=calibration.methods if calibration is not None else (),
            window=self.settings.radius_recalibration_window,
            metrics=resources.metrics,
        )
        await asyncio.to_thread(self.recalibration.refresh)
        if resources.forecast_cache is not None and self.recalibration.enabled:
            resources.forecast_cache.radius_multiplier = self.recalibration.multiplier
        self.verifier = ForecastVerifier(
            self.database,
            resources.store,
            resources.metrics,
            interval_s=self.settings.verification_interval_s or 1.0,
            settle_s=settle_s(self.settings.window_resolution_s),
            before_cycle=lambda: writer.flush(timeout_s=1.0),
            recalibration=self.recalibration,
        )
        if self.settings.verification_interval_s > 0:
            self.verifier.start()
            resources.report_listeners.append(self.verifier.notify)
        elif self.recalibration.enabled:
            self.verifier.start_refresh(RECALIBRATION_REFRESH_S)
        self.registry = resources.metrics.registry
        self._collector = ForecastLogCollector(self.writer)
        self.registry.register(self._collector)
        await asyncio.to_thread(self.guard.prime)
        resources.forecast_sink = self
        resources.readiness_checks.append(self.database_ready)

    def _model_card(self, resources: Resources) -> ModelCard | None:
        """The sidecar of the model to record; ModelError when the model file is present but
        does not match its sidecar (the service refuses to start rather than serve it)."""
        if resources.policy is not None:
            return resources.policy.card
        model_path = Path(self.settings.model_path)
        card_path = sidecar_path(model_path)
        if not (model_path.is_file() and card_path.is_file()):
            return None  # no model shipped: the named fallbacks serve, readiness says so
        try:
            card = ModelCard.load(card_path)
        except ValueError as exc:
            raise ModelError(f"model sidecar {card_path} is unreadable: {exc}") from exc
        verify_model_file(onnx_path=model_path, card=card)
        return card

    def _record_model(self, model_path: Path, card: ModelCard) -> int:
        """Registry id of the loaded model (:func:`record_model`)."""
        assert self.database is not None
        return record_model(self.database, model_path, card)

    async def stop(self) -> None:
        """Stop verifying, flush the log (bounded wait), unregister its metrics, close the
        database."""
        if self.verifier is not None:
            await self.verifier.stop()
            self.verifier = None
        if self.writer is not None:
            await asyncio.to_thread(self.writer.stop, timeout_s=5.0)
            self.writer = None
        if self._collector is not None and self.registry is not None:
            self.registry.unregister(self._collector)
            self._collector = None
        if self.database is not None:
            self.database.dispose()
            self.database = None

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


def registry_id(database: Database, model_path: Path, card: ModelCard) -> int:
    """The registry id of the model file (checked against its sidecar) without counting a load
    of it; recorded as one if no replica has recorded it yet (``vts verify``)."""
    digest = verify_model_file(onnx_path=model_path, card=card)
    with database.session() as session:
        record = model_with_digest(session, digest)
        if record is not None:
            return int(record.id)
    return record_model(database, model_path, card)


def record_model(database: Database, model_path: Path, card: ModelCard) -> int:
    """Record a load of the model in the registry; its id. Two replicas starting together may
    both insert the same new file: the loser's unique-key error is retried once as an update."""
    for attempt in range(2):
        try:
            with database.session() as session:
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
        except IntegrityError:
            if attempt == 1:
                raise
    raise AssertionError("unreachable")


def _document_api_keys(app: FastAPI) -> None:
    """Declare the ``X-API-Key`` scheme and the 401/403 answers on every ``/v1`` operation of
    the OpenAPI document (the middleware enforces them; routers stay unaware of keys)."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes["ApiKey"] = {
            "type": "apiKey",
            "in": "header",
            "name": "X-API-Key",
            "description": "Required once any key exists (`vts keys create`).",
        }
        for path, operations in schema.get("paths", {}).items():
            if not path.startswith("/v1/"):
                continue
            for operation in operations.values():
                operation["security"] = [{"ApiKey": []}]
                responses = operation.setdefault("responses", {})
                responses.setdefault("401", {"description": "Missing, unknown or revoked key."})
                responses.setdefault("403", {"description": "The key lacks the needed scope."})
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """500 with a fixed body; the traceback goes to the log, never to the client."""
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal server error"}, status_code=500)
