"""``vts verify``: the live verification in a process of its own, beside the API replicas.

By default each API replica verifies (:mod:`service.verification`): its scoring and the SQL
around it run on threads of the API process, and those threads hold the interpreter lock
against the event loop that answers forecasts. Under a steady feed the points of earlier
forecasts keep falling due, so the verification runs all the time, and single forecasts wait
for it: ``reports/bench-verify-process/`` measures the tail with it in the API and here. For
production, run the API with ``VTS_VERIFICATION_INTERVAL_S=0`` (its replicas then only read the
live recalibration every 5 s) and one ``vts verify`` on the same Redis and database.

What the worker does, every ``--interval-s``:

1. Reads the vessels an ingest stored reports of since its last cycle from the Redis vessel
   index every replica writes (``{prefix}:vessels``, each vessel with the server time of its
   latest ingest). Each read reaches :data:`OVERLAP_S` back, for the replicas' clocks and
   ingests in flight, and queues only the vessels whose time changed since the last read.
2. Reads the time of each one's latest stored fix: 4 bytes of its window, not the window
   (:meth:`service.window_store.RedisWindowStore.latest_fix_times`).
3. Queues them on a :class:`service.verification.ForecastVerifier` and runs its cycle: the same
   code as the in-API verifier (which vessels have a point due, their windows, the scores, the
   claims), so API replicas and workers that verify side by side never score a point twice.
   The live recalibration of ``radius90_km`` moves in the same transaction, as in the API.

At start it queues every vessel in the index (the vessels heard within the expiry time), so
points that fell due while no verifier ran are scored at the first cycles. It needs Redis (the
in-process store lives inside one API process) and migrates the database like a replica does.
The verification series (``vts_forecast_error_km``, ``vts_forecast_scored_total``,
``vts_forecast_within_radius_total``, ``vts_radius_multiplier``) are served on
``--metrics-port``, and a log line every minute says how many score rows it wrote. SIGTERM or
SIGINT stops it after the cycle in flight.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Final

from service.config import Settings, get_settings
from service.core.model_card import ModelCard, sidecar_path
from service.db.engine import Database
from service.errors import DatabaseUnavailableError, ModelError, SchemaError, StoreUnavailableError
from service.metrics import Metrics
from service.recalibration import LiveRecalibration
from service.verification import ForecastVerifier, settle_s
from service.window_store import RedisWindowStore

log = logging.getLogger("vts.verify")

#: The series a worker counts and serves (:meth:`service.metrics.Metrics.keep_only`).
SERIES: Final = ("forecast_error", "forecast_scored", "forecast_within_radius", "radius_multiplier")

#: Seconds between the worker's progress lines in its log.
PROGRESS_S: Final = 60.0
#: Seconds each read of the vessel index reaches back before the newest ingest time it saw:
#: replicas' clocks differ, and an ingest stamps its vessels before its write lands. Of what it
#: reads, only the vessels whose time changed since the last read are queued, so a replica
#: whose clock is up to this much behind the others is still heard.
OVERLAP_S: Final = 60.0


class VerifyWorker:
    """One verifier fed from the Redis vessel index instead of the API's ingest routes."""

    def __init__(
        self,
        verifier: ForecastVerifier,
        store: RedisWindowStore,
        *,
        overlap_s: float = OVERLAP_S,
    ) -> None:
        self.verifier = verifier
        self.store = store
        self.overlap_s = overlap_s
        self._since = -math.inf
        """Read the index from here on (epoch s, exclusive): at first, every vessel in it."""
        self._seen: dict[int, float] = {}
        """The index's time of each vessel read since ``_since`` (what is new is what changed)."""
        self._failing = False

    async def poll(self) -> int:
        """Queue the vessels heard since the last poll on the verifier; how many. A store
        failure queues nothing and reads the same interval again next time."""
        try:
            read = await self.store.heard_since(self._since)
            heard = {m: t for m, t in read.items() if self._seen.get(m) != t}
            latest = await self.store.latest_fix_times(list(heard)) if heard else {}
        except StoreUnavailableError as exc:
            if not self._failing:
                log.warning("verify: cannot read the vessel index, will retry: %s", exc)
            self._failing = True
            return 0
        if self._failing:
            log.info("verify: reading the vessel index again")
        self._failing = False
        self._seen.update(heard)
        if read:
            self._since = max(self._since, max(read.values()) - self.overlap_s)
            self._seen = {m: t for m, t in self._seen.items() if t > self._since}
        if latest:
            self.verifier.notify(latest)
        return len(latest)

    async def cycle(self) -> int:
        """One poll, one verification cycle, one read of the recalibration; score rows
        written."""
        await self.poll()
        written = await self.verifier.run_once()
        await self.verifier.refresh_recalibration()
        return written

    async def run(self, stop: asyncio.Event, *, progress_s: float = PROGRESS_S) -> None:
        """Cycles every ``verifier.interval_s`` until ``stop`` is set; a log line every
        ``progress_s`` with the score rows written since the last one and the vessels queued."""
        loop = asyncio.get_running_loop()
        next_line, written = loop.time() + progress_s, 0
        while not stop.is_set():
            written += await self.cycle()
            if loop.time() >= next_line:
                log.info(
                    "verify: %d score rows written in the last %.0f s, %d vessels queued",
                    written,
                    progress_s,
                    self.verifier.queued,
                )
                next_line, written = loop.time() + progress_s, 0
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=self.verifier.interval_s)


def recalibration_for(
    settings: Settings, database: Database, metrics: Metrics
) -> LiveRecalibration | None:
    """The live recalibration of the served model (``VTS_MODEL_PATH``), keyed by its model
    registry id (:func:`service.operations.registry_id`: the replicas' record of the file,
    which the worker does not count as a load); None without a model file and its sidecar."""
    from service.operations import registry_id

    model_path = Path(settings.model_path)
    card_path = sidecar_path(model_path)
    if not (model_path.is_file() and card_path.is_file()):
        log.warning("verify: no model at %s: scoring without the live recalibration", model_path)
        return None
    try:
        card = ModelCard.load(card_path)
    except ValueError as exc:
        raise ModelError(f"model sidecar {card_path} is unreadable: {exc}") from exc
    model_id = registry_id(database, model_path, card)
    calibration = card.calibration
    return LiveRecalibration(
        database,
        model_id=model_id,
        calibrated_methods=calibration.methods if calibration is not None else (),
        window=settings.radius_recalibration_window,
        metrics=metrics,
    )


def worker_for(
    settings: Settings,
    database: Database,
    store: RedisWindowStore,
    metrics: Metrics,
    *,
    interval_s: float = 1.0,
) -> VerifyWorker:
    """The worker ``vts verify`` runs: a verifier with the API's settle rule and the served
    model's live recalibration (blocking: it reads the database)."""
    verifier = ForecastVerifier(
        database,
        store,
        metrics,
        interval_s=interval_s,
        settle_s=settle_s(settings.window_resolution_s),
        recalibration=recalibration_for(settings, database, metrics),
    )
    return VerifyWorker(verifier, store)


async def serve(
    settings: Settings, *, interval_s: float, stop: asyncio.Event, metrics: Metrics
) -> None:
    """Open the database and Redis, then verify until ``stop`` (the ``vts verify`` loop),
    counting into ``metrics``."""
    from service.db.migrate import open_database
    from service.resources import build_store

    assert settings.redis_url, "vts verify needs VTS_REDIS_URL"
    database = await asyncio.to_thread(open_database, settings.database_url)
    store = build_store(settings)
    assert isinstance(store, RedisWindowStore)
    try:
        worker = await asyncio.to_thread(
            worker_for, settings, database, store, metrics, interval_s=interval_s
        )
        log.info("verify: every %.3g s, Redis prefix %r", interval_s, settings.redis_key_prefix)
        await worker.run(stop)
    finally:
        await store.aclose()
        database.dispose()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``vts verify`` options."""
    parser.add_argument(
        "--interval-s", type=float, default=1.0, help="seconds between cycles (default 1)"
    )
    parser.add_argument(
        "--metrics-port", type=int, default=None, help="serve Prometheus series on this port"
    )
    parser.add_argument("--metrics-host", default="127.0.0.1", help="address of --metrics-port")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``vts verify``: exit 0 when stopped, 2 with one line on a setting or database error."""
    from service.app import configure_logging

    settings = get_settings()
    configure_logging(settings.log_level)
    if not settings.redis_url:
        print(
            "vts verify: VTS_REDIS_URL is not set. The worker reads the windows and the vessel "
            "index the API replicas keep in Redis; the in-process store lives inside one API "
            "process, which then verifies itself (VTS_VERIFICATION_INTERVAL_S > 0).",
            file=sys.stderr,
        )
        return 2
    from service.resources import redis_url_problem

    problem = redis_url_problem(settings)
    if problem is not None:
        print(f"vts verify: {problem}", file=sys.stderr)
        return 2
    if not (args.interval_s > 0 and math.isfinite(args.interval_s)):
        print(f"vts verify: --interval-s must be > 0, got {args.interval_s}", file=sys.stderr)
        return 2
    metrics = Metrics().keep_only(SERIES)
    if args.metrics_port is not None:
        from prometheus_client import start_http_server

        start_http_server(args.metrics_port, addr=args.metrics_host, registry=metrics.registry)

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await serve(settings, interval_s=args.interval_s, stop=stop, metrics=metrics)

    try:
        asyncio.run(run())
    except (DatabaseUnavailableError, SchemaError, ModelError) as exc:
        print(f"vts verify: {exc}", file=sys.stderr)
        return 2
    return 0
