"""Live recalibration of ``radius90_km``: the radii follow the coverage verified on these waters.

The sidecar's radii are calibrated on the training data's waters (:mod:`service.core.uncertainty`).
In other waters they can cover less or more than 90 % (``reports/calibration.md``: 72.8 % at 4 h
with US coastal held out, 83.6 % at 1 h with New York held out). The live verification
(:mod:`service.verification`) learns, as each forecast comes true, whether its point fell within
the radius it was served with; this module turns that into one multiplier per horizon by adaptive
conformal inference (Gibbs & Candes 2021, "Adaptive conformal inference under distribution
shift"):

    log m_k  +=  gamma * (misses - 0.1 * scored)      (bounded to RECALIBRATION_BOUNDS)

over the points of horizon ``k`` that a verification cycle scored (:func:`recalibration_step`).
Over any long stretch the served radii then cover 90 % of the points whatever the waters, without
a fitted model of the shift: too many misses grow the radii, too many hits shrink them. The
served radius is the sidecar's times ``m_k``, never wider than the 30 kn bound
(:func:`service.core.uncertainty.radius90_km`); points whose radius is the conservative bound
(a method the sidecar does not calibrate) neither move ``m`` nor are scaled.

Where the state lives: ``radius_recalibration`` (one row per loaded model, by its registry id, and
horizon). The verifier that claims a forecast's points moves the rows in the same transaction
with one atomic ``UPDATE`` per horizon (:func:`service.db.repository.step_recalibration`), so each
point moves ``m`` once however many replicas verify, and the state survives restarts. Every
replica reads the rows after each verification cycle (one small query a second) and serves new
forecasts with them; a forecast already in the forecast cache keeps the radius it was computed
with until the vessel's next report. A new model file starts again from ``m = 1``.
``VTS_RADIUS_RECALIBRATION_GAMMA=0`` serves the sidecar's radii unchanged.

What it buys, simulated on every held-out rotation with this rule (``reports/calibration.md``,
"Simulation: live recalibration from verification"), and through the running service
(``benchmarks/bench_live_recalibration.py``).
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
    RECALIBRATION_GAMMA,
    recalibration_step,
)
from service.db.engine import Database
from service.db.repository import ensure_recalibration, recalibration_rows, step_recalibration
from service.metrics import Metrics

log = logging.getLogger("vts.recalibration")


class LiveRecalibration:
    """The multipliers of one replica's model: moved by its verifier, read by its forecasts."""

    def __init__(
        self,
        database: Database,
        *,
        model_id: int | None,
        calibrated_methods: Collection[str],
        gamma: float = RECALIBRATION_GAMMA,
        bounds: tuple[float, float] = RECALIBRATION_BOUNDS,
        coverage: float = COVERAGE,
        horizons_h: int = MAX_HORIZON_H,
        metrics: Metrics | None = None,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
    ) -> None:
        """``model_id``: the registry id of the served model (None: no model, nothing to
        recalibrate); ``calibrated_methods``: the methods the sidecar's table calibrates (the
        only points that move ``m``)."""
        if gamma < 0:
            raise ValueError("gamma must be >= 0")
        if not 0 < bounds[0] <= 1 <= bounds[1]:
            raise ValueError("bounds must hold 1")
        self.database = database
        self.model_id = model_id
        self.calibrated_methods = frozenset(calibrated_methods)
        self.gamma = gamma
        self.bounds = bounds
        self.log_bounds = (float(np.log(bounds[0])), float(np.log(bounds[1])))
        self.coverage = coverage
        self.horizons_h = horizons_h
        self.metrics = metrics
        self.clock = clock
        self._multiplier: FloatArray | None = None
        self._rows: list[dict[str, Any]] = []
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """Whether radii are recalibrated at all (a model is loaded and gamma > 0)."""
        return self.model_id is not None and self.gamma > 0 and bool(self.calibrated_methods)

    def prime(self) -> None:
        """Create this model's rows if needed and read them (blocking: a worker thread)."""
        if not self.enabled:
            return
        assert self.model_id is not None
        with self.database.session() as session:
            ensure_recalibration(
                session, model_id=self.model_id, horizons_h=self.horizons_h, now=self.clock()
            )
        self.refresh()

    def multiplier(self) -> FloatArray | None:
        """Per horizon 1..H the factor new forecasts' radii are served with; None when off or
        before the first read (the sidecar's radii)."""
        return self._multiplier

    def record(self, session: Any, scored: Iterable[tuple[int | None, Mapping[str, Any]]]) -> None:
        """Move the multipliers by freshly verified points, inside the verifier's transaction:
        ``scored`` holds ``(model_id of the forecast, score row)``; rows without a radius (the
        constant-velocity reference), of methods the sidecar does not calibrate, or of a
        forecast issued without a model are skipped."""
        if not self.enabled:
            return
        counts: dict[int, dict[int, list[int]]] = {}
        for model_id, row in scored:
            if model_id is None or row.get("within_radius") is None:
                continue
            if row["method"] not in self.calibrated_methods:
                continue
            k = int(row["horizon_h"])
            n = counts.setdefault(model_id, {}).setdefault(k, [0, 0])
            n[0] += 1
            n[1] += 0 if row["within_radius"] else 1
        now = self.clock()
        for model_id, by_h in counts.items():
            steps = {
                k: (
                    recalibration_step(missed, n, gamma=self.gamma, coverage=self.coverage),
                    n,
                    missed,
                )
                for k, (n, missed) in by_h.items()
            }
            ensure_recalibration(
                session, model_id=model_id, horizons_h=max(self.horizons_h, *by_h), now=now
            )
            step_recalibration(
                session, model_id=model_id, steps=steps, log_bounds=self.log_bounds, now=now
            )

    def step(self, missed: int, scored: int) -> float:
        """The change of ``log m`` after ``scored`` points of which ``missed`` fell outside."""
        return recalibration_step(missed, scored, gamma=self.gamma, coverage=self.coverage)

    def refresh(self) -> None:
        """Read this model's multipliers (blocking: a worker thread); failures keep the last
        ones (the verifier logs database trouble)."""
        if not self.enabled:
            return
        assert self.model_id is not None
        with self.database.session() as session:
            rows: list[dict[str, Any]] = [
                {
                    "horizon_h": int(r.horizon_h),
                    "multiplier": float(np.exp(r.log_multiplier)),
                    "scored": int(r.scored),
                    "missed": int(r.missed),
                }
                for r in recalibration_rows(session, model_id=self.model_id)
            ]
        m = np.ones(self.horizons_h)
        for row in rows:
            k = int(row["horizon_h"])
            if 1 <= k <= self.horizons_h:
                m[k - 1] = float(row["multiplier"])
        with self._lock:
            self._rows = rows
            self._multiplier = m
        if self.metrics is not None:
            for k, value in enumerate(m.tolist(), start=1):
                self.metrics.radius_multiplier.labels(str(k)).set(value)

    def state(self) -> dict[str, Any]:
        """What ``GET /v1/verification`` shows: whether it is on, gamma, and per horizon the
        multiplier with the verified points behind it."""
        with self._lock:
            rows = list(self._rows)
        return {
            "enabled": self.enabled,
            "gamma": self.gamma,
            "by_horizon": {
                str(r["horizon_h"]): {
                    "multiplier": r["multiplier"],
                    "scored": r["scored"],
                    "missed": r["missed"],
                }
                for r in rows
            },
        }
