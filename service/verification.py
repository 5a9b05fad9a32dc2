"""Live verification: every logged forecast point is scored once against the track that came true.

When a vessel's reports are ingested, its MMSI is queued (:meth:`ForecastVerifier.notify`, called
by the ingest routes). About once a second the verifier asks the database which queued vessels
have logged forecasts with points not yet scored, reads only those vessels' windows from the store
(one round trip) and, in a worker thread, scores their pending forecasts
(:func:`service.db.repository.pending_forecasts`). A point is due once the vessel's latest report
is ``settle_s`` past it (two window slots by default, so the stored fixes around the point are
final: a later report in the same slot can no longer replace them); it is then scored against the
stored track linearly interpolated at the point's time
(:func:`truths_at`, between fixes at most 1 h apart; a point the window
no longer covers, or that falls in a gap, is passed over unscored). Beside each served point the
constant-velocity forecast from the same origin (the last hour's move before the origin, the
service's own fallback) is scored as method ``constant-velocity-reference``, so the model is
always set against what a console already draws.

Each point is scored once however many replicas run: a verifier first claims points ``k+1..m`` of
a forecast with an atomic compare-and-set on ``forecast_log.scored_h``
(:func:`service.db.repository.claim_many`) and writes their scores in the same transaction; a
replica that loses the race writes nothing. The Prometheus series (``vts_forecast_error_km``,
``vts_forecast_scored_total``, ``vts_forecast_within_radius_total``) are counted by the replica
that committed, after the commit. ``GET /v1/verification`` aggregates the scores in SQL, so they
survive restarts. In the same transaction the scored points move the live recalibration of
``radius90_km`` (:mod:`service.recalibration`), which every replica reads back after each cycle.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from service.background import stop_background
from service.core.ais import VOYAGE_GAP_S
from service.core.geodesy import FloatArray, delta_lon_deg, haversine_km, wrap_lon_deg
from service.core.kinematics import constant_velocity
from service.core.resample import hourly_history
from service.db.engine import Database
from service.db.forecast_log import parse_time
from service.db.models import ForecastLogEntry
from service.db.repository import (
    claim_many,
    insert_scores,
    next_due_by_vessel,
    pending_forecasts,
)
from service.metrics import Metrics
from service.recalibration import LiveRecalibration
from service.window_store import Track, WindowStore

log = logging.getLogger("vts.verification")

#: Window slots a vessel's latest report must be past a point before it is scored: by then a
#: later report in the same slot can no longer replace the stored fixes around the point.
SETTLE_SLOTS: Final = 2


def settle_s(window_resolution_s: float) -> float:
    """How far the latest report must be past a point before it is scored (:data:`SETTLE_SLOTS`
    window slots); every verifier, in the API or ``vts verify``, uses this."""
    return SETTLE_SLOTS * float(window_resolution_s)


#: The method label of the constant-velocity forecast from the same origin as a served one.
REFERENCE_METHOD: Final = "constant-velocity-reference"
#: Most vessels verified per cycle (the rest wait for the next).
MAX_VESSELS_PER_CYCLE: Final = 2_000


def truths_at(
    track: Track, t_s: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """The stored track at times ``t_s``: ``(lat, lon, ok)``, linear interpolation between
    the two fixes around each time; ``ok`` False (and the position NaN) outside the window or
    inside a gap over 1 h. A few array operations per forecast, not a call per point (a
    centre's verifier scores thousands of points a second)."""
    t = track.t_s
    tq = np.asarray(t_s, np.float64)
    hi = np.searchsorted(t, tq, side="left").clip(0, t.size - 1)  # first fix at or after
    lo = np.maximum(hi - 1, 0)
    hit = t[hi] == tq
    ok = (tq >= t[0]) & (tq <= t[-1]) & (hit | (t[hi] - t[lo] <= VOYAGE_GAP_S))
    span = t[hi] - t[lo]
    w = np.divide(tq - t[lo], span, out=np.zeros_like(tq), where=span > 0)
    lat0, lon0 = track.lat_deg[lo], track.lon_deg[lo]
    lat = np.where(hit, track.lat_deg[hi], lat0 + w * (track.lat_deg[hi] - lat0))
    lon = np.where(
        hit, track.lon_deg[hi], wrap_lon_deg(lon0 + w * delta_lon_deg(lon0, track.lon_deg[hi]))
    )
    return np.where(ok, lat, np.nan), np.where(ok, lon, np.nan), ok


def reference_forecast(
    track: Track, origin: tuple[float, float, float], steps: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Constant velocity ``[steps]`` (lat, lon) from the track as it stood at the forecast's
    origin ``(t_s, lat, lon)``: the stored fixes before it plus the origin fix itself (a later
    report in the same window slot may have replaced it since). The service's fallback rule, the
    last hour's move; None without an hour of track."""
    t0, lat0, lon0 = origin
    keep = track.t_s < t0
    if not keep.any():
        return None
    t = np.append(track.t_s[keep], t0)
    hist = hourly_history(
        t, np.append(track.lat_deg[keep], lat0), np.append(track.lon_deg[keep], lon0), steps=1
    )
    if hist.history_h < 1:
        return None
    lat, lon = constant_velocity(hist.lat_deg[None, :], hist.lon_deg[None, :], steps)
    return lat[0], lon[0]


@dataclass(frozen=True)
class PointScores:
    """What :func:`score_entry` found for one logged forecast."""

    through_h: int
    """Leading points done after this pass (scored, or passed over as unscorable)."""
    rows: list[dict[str, Any]]
    """Score rows (``forecast_scores`` columns) for the newly done points."""


def score_entry(
    entry: ForecastLogEntry, track: Track, *, now: datetime, settle_s: float = 0.0
) -> PointScores:
    """Score the points of ``entry`` after its ``scored_h`` that ``track``'s latest fix is at
    least ``settle_s`` past."""
    latest = float(track.t_s[-1]) - settle_s
    pending = entry.points[entry.scored_h :]
    t_p = np.array([parse_time(p["timestamp"]).timestamp() for p in pending], np.float64)
    due = int(np.argmax(t_p > latest)) if np.any(t_p > latest) else len(pending)
    through = entry.scored_h + due
    rows: list[dict[str, Any]] = []
    if due == 0:
        return PointScores(through_h=through, rows=rows)
    points = pending[:due]
    true_lat, true_lon, ok = truths_at(track, t_p[:due])
    if not ok.any():
        return PointScores(through_h=through, rows=rows)
    errors = haversine_km(
        np.array([float(p["lat"]) for p in points]),
        np.array([float(p["lon"]) for p in points]),
        true_lat,
        true_lon,
    )
    origin_s = parse_time(entry.origin_time).timestamp()
    reference = reference_forecast(
        track, (origin_s, entry.origin_lat, entry.origin_lon), len(entry.points)
    )
    ks = np.array([int(p["horizon_h"]) for p in points])
    ref_errors = (
        haversine_km(reference[0][ks - 1], reference[1][ks - 1], true_lat, true_lon)
        if reference is not None
        else None
    )
    base = {
        "forecast_id": entry.id,
        "issued_at": entry.issued_at,
        "scored_at": now,
        "model_id": entry.model_id,
    }
    factors = entry.radius_multiplier
    for j, point in enumerate(points):
        if not ok[j]:
            continue
        k = int(ks[j])
        error = float(errors[j])
        radius = point.get("radius90_km")
        ratio = None
        if radius is not None and float(radius) > 0:
            scale = float(factors[k - 1]) if factors and len(factors) >= k else 1.0
            ratio = error * scale / float(radius)  # error / the sidecar's own radius
        rows.append(
            {
                **base,
                "method": entry.method,
                "horizon_h": k,
                "error_km": error,
                "radius90_km": None if radius is None else float(radius),
                "within_radius": None if radius is None else bool(error <= float(radius)),
                "radius_ratio": ratio,
            }
        )
        if ref_errors is not None:
            rows.append(
                {
                    **base,
                    "method": REFERENCE_METHOD,
                    "horizon_h": k,
                    "error_km": float(ref_errors[j]),
                    "radius90_km": None,
                    "within_radius": None,
                    "radius_ratio": None,
                }
            )
    return PointScores(through_h=through, rows=rows)


class ForecastVerifier:
    """Scores logged forecasts as their vessels' reports arrive; see the module docstring."""

    def __init__(
        self,
        database: Database,
        store: WindowStore,
        metrics: Metrics | None = None,
        *,
        interval_s: float = 1.0,
        settle_s: float = 600.0,
        before_cycle: Callable[[], object] | None = None,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
        recalibration: LiveRecalibration | None = None,
    ) -> None:
        """``before_cycle`` runs in the worker thread before each cycle (the app flushes its
        own forecast log there, so its latest forecasts are in the database); ``settle_s``: how
        far the latest report must be past a point before it is scored (two window slots);
        ``recalibration``: moved by the scored points, read back after every cycle."""
        self.database = database
        self.store = store
        self.metrics = metrics
        self.interval_s = interval_s
        self.settle_s = settle_s
        self.before_cycle = before_cycle
        self.clock = clock
        self.recalibration = recalibration
        self._dirty: set[int] = set()
        self._latest: dict[int, float] = {}
        """The newest report time notified per queued vessel."""
        self._task: asyncio.Task[None] | None = None
        self.scored_total = 0
        """Score rows this verifier committed (served points and references)."""
        self.lost_claims_total = 0
        """Forecasts another verifier claimed first."""
        self._failing = False
        self._stopping = False
        self._cycle = asyncio.Lock()

    def notify(self, latest: Mapping[int, float]) -> None:
        """Queue vessels that have new reports, given as ``{mmsi: time of the latest report
        stored}`` (never blocks, never raises)."""
        for mmsi, t_s in latest.items():
            if t_s > self._latest.get(mmsi, -math.inf):
                self._latest[mmsi] = t_s
        self._dirty.update(latest.keys())

    @property
    def queued(self) -> int:
        """Vessels waiting for the next cycle."""
        return len(self._dirty)

    async def run_once(self) -> int:
        """One cycle over the queued vessels (after any cycle in flight); returns the score rows
        written. On a store or database failure the vessels stay queued for the next cycle."""
        async with self._cycle:
            return await self._run_cycle()

    async def _run_cycle(self) -> int:
        if not self._dirty:
            return 0
        mmsis = sorted(self._dirty)[:MAX_VESSELS_PER_CYCLE]
        self._dirty.difference_update(mmsis)
        latest = {m: self._latest.pop(m, math.inf) for m in mmsis}
        try:
            if self.before_cycle is not None:
                await asyncio.to_thread(self.before_cycle)
            waiting = await asyncio.to_thread(self._waiting, latest)
            written = 0
            if waiting:
                tracks = await self.store.windows(waiting)
                written = await asyncio.to_thread(self.score_tracks, tracks)
        except Exception as exc:  # store or database down: keep them queued
            self.notify(latest)
            if not self._failing:
                log.warning("verification cycle failed, will retry: %s", exc)
            self._failing = True
            return 0
        if self._failing:
            log.info("verification: working again")
        self._failing = False
        return written

    def _waiting(self, latest: Mapping[int, float]) -> list[int]:
        """The vessels with a logged point that their latest report has made scorable (at
        least ``settle_s`` past it): a vessel reporting every few seconds is queued every
        cycle, but its points fall due once an hour, and reading its window and its pending
        forecasts in between would find nothing to score. A vessel passed over here is queued
        again by its next report."""
        with self.database.session() as session:
            due = next_due_by_vessel(session, mmsis=list(latest))
        return sorted(m for m, t_due in due.items() if t_due <= latest[m] - self.settle_s)

    def score_tracks(self, tracks: Mapping[int, Track]) -> int:
        """Score every pending forecast of these vessels against their tracks (one
        transaction); returns the score rows written."""
        tracks = {m: t for m, t in tracks.items() if len(t) > 0}
        if not tracks:
            return 0
        now = self.clock()
        # Only forecasts with a point the newest of these tracks makes scorable (score_entry
        # decides per vessel): the others wait for their next point.
        newest_s = max(float(t.t_s[-1]) for t in tracks.values()) - self.settle_s
        due_by = datetime.fromtimestamp(newest_s, UTC)
        with self.database.session() as session:
            results = {}
            for entry in pending_forecasts(session, mmsis=list(tracks), due_by=due_by):
                result = score_entry(entry, tracks[entry.mmsi], now=now, settle_s=self.settle_s)
                if result.through_h > entry.scored_h:
                    results[entry.id] = (entry.scored_h, result)
            claims = [(i, k, r.through_h) for i, (k, r) in results.items()]
            won = claim_many(session, claims=claims)
            self.lost_claims_total += len(results) - len(won)
            written = [row for i in sorted(won) for row in results[i][1].rows]
            insert_scores(session, rows=written)
            if self.recalibration is not None:
                self.recalibration.record(session, written)
        self.scored_total += len(written)
        if self.metrics is not None:
            m = self.metrics
            for row in written:
                labels = (str(row["horizon_h"]), row["method"])
                m.forecast_error.labels(*labels).observe(row["error_km"])
                if row["within_radius"] is not None:
                    m.forecast_scored.labels(*labels).inc()
                    if row["within_radius"]:
                        m.forecast_within_radius.labels(*labels).inc()
        return len(written)

    async def drain(self, *, timeout_s: float = 10.0) -> None:
        """Run cycles until nothing is queued and no cycle is in flight, then read the
        recalibration back (tests, shutdown)."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        while True:
            await self.run_once()
            if not self._dirty or asyncio.get_running_loop().time() >= deadline:
                await self.refresh_recalibration()
                return

    def start(self) -> None:
        """Start the background cycle (on the running event loop)."""
        if self._task is None:
            self._task = asyncio.create_task(self._loop(), name="vts-verification")

    def start_refresh(self, period_s: float) -> None:
        """Only read the live recalibration back, every ``period_s`` (a replica started with
        ``VTS_VERIFICATION_INTERVAL_S=0`` serves the multipliers the verifying replicas
        compute, rather than those it read at start)."""
        if self._task is None:
            self._task = asyncio.create_task(
                self._refresh_loop(period_s), name="vts-recalibration-refresh"
            )

    async def _refresh_loop(self, period_s: float) -> None:
        self._stopping = False
        while not self._stopping:
            await asyncio.sleep(period_s)
            if self._stopping:
                return
            await self.refresh_recalibration()

    async def stop(self) -> None:
        """Stop the background cycle (bounded: :func:`service.background.stop_background`)."""
        task, self._task = self._task, None
        if task is not None:
            self._stopping = True
            await stop_background(task)

    async def _loop(self) -> None:
        self._stopping = False
        while not self._stopping:
            await asyncio.sleep(self.interval_s)
            if self._stopping:
                return
            await self.run_once()
            await self.refresh_recalibration()

    async def refresh_recalibration(self) -> None:
        """Read the live recalibration back (what this and the other replicas' cycles moved);
        a database failure keeps the multipliers it had."""
        if self.recalibration is None or not self.recalibration.enabled:
            return
        try:
            await asyncio.to_thread(self.recalibration.refresh)
        except Exception as exc:
            if not self._failing:
                log.warning("recalibration read failed, keeping the last multipliers: %s", exc)


@dataclass(frozen=True)
class HorizonScore:
    """The verification of one method at one horizon."""

    n: int
    rmse_km: float
    mae_km: float
    coverage90: float | None
    """Share of the points within their radius90_km (None: no radius, the reference)."""


def verification_summary(
    database: Database, *, since: datetime, until: datetime
) -> dict[str, dict[str, HorizonScore]]:
    """``{method: {"<horizon_h>": HorizonScore}}`` over forecasts issued in ``[since, until)``."""
    from service.db.repository import score_summaries

    with database.session() as session:
        rows = score_summaries(session, since=since, until=until)
    out: dict[str, dict[str, HorizonScore]] = {}
    for r in rows:
        out.setdefault(r.method, {})[str(r.horizon_h)] = HorizonScore(
            n=r.n,
            rmse_km=float(np.sqrt(r.sum_sq_km2 / r.n)),
            mae_km=r.sum_abs_km / r.n,
            coverage90=r.n_within / r.n_with_radius if r.n_with_radius else None,
        )
    return out


def default_until(now: datetime | None = None) -> datetime:
    """The end of an open interval: just after now (server clock)."""
    return (now or datetime.now(UTC)) + timedelta(seconds=1)
