"""Live recalibration of ``radius90_km``: the radii follow the coverage verified on these waters.

The sidecar's radii are calibrated on the training data's waters (:mod:`service.core.uncertainty`).
In other waters they cover less or more than 90 % (``reports/calibration.md``: 72.8 % at 4 h
with US coastal held out, 83.6 % at 1 h with New York held out). The live verification
(:mod:`service.verification`) scores every served point as it comes true; for the points of
methods the sidecar calibrates it also keeps the *ratio* of the error to the sidecar's own radius
(the served radius divided by the factor it was served with, which the forecast log records).
Per served model and horizon ``k`` the factor new forecasts are served with is

    m_k = the conformal quantile (ceil((n + 1) 0.9)-th smallest) of those ratios over the
          n most recent verified points (n <= VTS_RADIUS_RECALIBRATION_WINDOW, default 1,000)

(:func:`service.core.uncertainty.recalibration_multiplier`): split conformal calibration on the
deployment's own recent forecasts, with the sidecar's radius as the score's scale (so the
situation-dependence of the radius is kept and only its level is re-fitted), 1 until 50 points
have come true, within 0.25-5. Until a horizon has its 50 points it is served with the widening
(never a narrowing) of the nearest shorter horizon that has them
(:func:`service.core.uncertainty.served_multipliers`): 1 h points come true first, and on new
waters the sidecar's radii are off at every horizon alike. The served radius is the sidecar's
times ``m_k``, never wider than the 30 kn bound (:func:`service.core.uncertainty.radius90_km`);
points whose radius is the conservative bound (a method the sidecar does not calibrate) are
neither scored into it nor scaled.

Why not adaptive conformal inference (ACI, Gibbs & Candes 2021, ``log m += gamma (miss -
0.1)``), which ``reports/calibration.md`` also simulates: its feedback is the served radius's own
hits and misses, and here each arrives 1-4 h after the forecast. A centre serving thousands of
forecasts an hour would step ``m`` thousands of times on misses of forecasts that were served
before the first step took effect, overshoot to a bound, then swing back: the steps depend on the
traffic. The quantile of ratios to the *unscaled* radius is open loop: it estimates the factor
directly, whatever the traffic and the delay.

Where the state lives: ``radius_recalibration`` (one row per loaded model, by its registry id, and
horizon). The verifier that claims and scores points recomputes the rows of the horizons it
scored from ``forecast_scores`` in the same transaction, holding the row meanwhile
(:func:`service.db.repository.lock_recalibration`), so replicas recompute it one at a time, the
last one reads every committed score, and the state survives restarts. Every replica reads the
rows after each verification cycle (one small query a second) and serves new forecasts with
them; a forecast already in the forecast cache keeps the radius it was computed with until the
vessel's next report. A new model file starts again from the sidecar (``m = 1``).
``VTS_RADIUS_RECALIBRATION_WINDOW=0`` serves the sidecar's radii unchanged.

Measured through the running service on held-out waters: ``benchmarks/bench_live_recalibration.py``
(``reports/live-recalibration.md``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Collection, Iterable, Mapping
from datetime import UTC, datetime
from typing import Any

import numpy as np

from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import FloatArray
from service.core.uncertainty import (
    COVERAGE,
    RECALIBRATION_BOUNDS,
    RECALIBRATION_MIN_N,
    RECALIBRATION_WINDOW,
    recalibration_multiplier,
    served_multipliers,
)
from service.db.engine import Database
from service.db.repository import (
    lock_recalibration,
    recalibration_rows,
    recent_ratios,
    save_recalibration,
)
from service.metrics import Metrics

log = logging.getLogger("vts.recalibration")


class LiveRecalibration:
    """The multipliers of one replica's model: recomputed by its verifier, read by its
    forecasts."""

    def __init__(
        self,
        database: Database,
        *,
        model_id: int | None,
        calibrated_methods: Collection[str],
        window: int = RECALIBRATION_WINDOW,
        min_n: int = RECALIBRATION_MIN_N,
        bounds: tuple[float, float] = RECALIBRATION_BOUNDS,
        coverage: float = COVERAGE,
        horizons_h: int = MAX_HORIZON_H,
        metrics: Metrics | None = None,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
    ) -> None:
        """``model_id``: the registry id of the served model (None: no model, nothing to
        recalibrate); ``calibrated_methods``: the methods the sidecar's table calibrates (the
        only points it reads); ``window``: the most recent verified points per horizon it
        reads (0: off)."""
        if window < 0 or min_n < 1:
            raise ValueError("window must be >= 0 and min_n >= 1")
        self.database = database
        self.model_id = model_id
        self.calibrated_methods = tuple(sorted(calibrated_methods))
        self.window = window
        self.min_n = min_n
        self.bounds = bounds
        self.coverage = coverage
        self.horizons_h = horizons_h
        self.metrics = metrics
        self.clock = clock
        self._multiplier: FloatArray | None = None
        self._rows: list[dict[str, Any]] = []
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """Whether radii are recalibrated at all (a model is loaded, its sidecar calibrates some
        method, and the window is not 0)."""
        return self.model_id is not None and self.window > 0 and bool(self.calibrated_methods)

    def multiplier(self) -> FloatArray | None:
        """Per horizon 1..H the factor new forecasts' radii are served with; None when off or
        before the first read (the sidecar's radii)."""
        return self._multiplier

    def record(self, session: Any, rows: Iterable[Mapping[str, Any]]) -> None:
        """Recompute the multipliers of the (model, horizon) pairs that ``rows`` (score rows
        just inserted in ``session``'s transaction) scored; rows without a ratio (the
        reference), of methods the sidecar does not calibrate, or of a forecast issued without
        a model change nothing."""
        if not self.enabled:
            return
        touched = sorted(
            {
                (int(r["model_id"]), int(r["horizon_h"]))
                for r in rows
                if r.get("model_id") is not None
                and r.get("radius_ratio") is not None
                and r["method"] in self.calibrated_methods
            }
        )
        now = self.clock()
        for model_id, horizon_h in touched:
            lock_recalibration(session, model_id=model_id, horizon_h=horizon_h, now=now)
            ratios = np.asarray(
                recent_ratios(
                    session,
                    model_id=model_id,
                    horizon_h=horizon_h,
                    methods=self.calibrated_methods,
                    limit=self.window,
                ),
                np.float64,
            )
            m = recalibration_multiplier(
                ratios, coverage=self.coverage, min_n=self.min_n, bounds=self.bounds
            )
            save_recalibration(
                session,
                model_id=model_id,
                horizon_h=horizon_h,
                multiplier=m,
                window_n=int(ratios.size),
                sidecar_coverage=float(np.mean(ratios <= 1.0)) if ratios.size else None,
                now=now,
            )

    def refresh(self) -> None:
        """Read this model's multipliers (blocking: a worker thread)."""
        if not self.enabled:
            return
        assert self.model_id is not None
        with self.database.session() as session:
            rows: list[dict[str, Any]] = [
                {
                    "horizon_h": int(r.horizon_h),
                    "multiplier": float(r.multiplier),
                    "points": int(r.window_n),
                    "sidecar_coverage": r.sidecar_coverage,
                }
                for r in recalibration_rows(session, model_id=self.model_id)
            ]
        own = np.ones(self.horizons_h)
        points = np.zeros(self.horizons_h, np.int64)
        for row in rows:
            k = int(row["horizon_h"])
            if 1 <= k <= self.horizons_h:
                own[k - 1] = float(row["multiplier"])
                points[k - 1] = int(row["points"])
        m = served_multipliers(own, points, min_n=self.min_n)
        for row in rows:
            k = int(row["horizon_h"])
            if 1 <= k <= self.horizons_h:
                row["served_multiplier"] = float(m[k - 1])
        with self._lock:
            self._rows = rows
            self._multiplier = m
        if self.metrics is not None:
            for k, value in enumerate(m.tolist(), start=1):
                self.metrics.radius_multiplier.labels(str(k)).set(value)

    def state(self) -> dict[str, Any]:
        """What ``GET /v1/verification`` shows: whether it is on, its window, and per horizon
        the multiplier with the points behind it and the sidecar radius's coverage on them."""
        with self._lock:
            rows = list(self._rows)
        return {
            "enabled": self.enabled,
            "window": self.window,
            "by_horizon": {
                str(r["horizon_h"]): {
                    "multiplier": r["multiplier"],
                    "served_multiplier": r.get("served_multiplier", r["multiplier"]),
                    "points": r["points"],
                    "sidecar_coverage": r["sidecar_coverage"],
                }
                for r in rows
            },
        }
