"""``radius90_km``: how far from a forecast point the vessel will be, with 90 % probability.

Split-conformal calibration (Vovk et al. 2005; Lei et al. 2018, "Distribution-free predictive
inference for regression"): on windows the model never fitted (the validation voyages), every
method's haversine error at each horizon is collected per *situation cell*, and the radius of a
cell is the finite-sample conformal quantile of its errors, the ``ceil((n + 1) * 0.9)``-th
smallest of ``n``. A new forecast whose situation falls in that cell then has its true position
within the radius with probability at least 90 % (under exchangeability with the calibration
windows), and close to 90 % rather than far above it.

The situation of a forecast is read from the same hourly history the forecast starts from:

- ``speed_km_h``: the length of the last hour's displacement (the reported SOG when the vessel has
  less than an hour of continuous track); bins of :attr:`RadiusCalibration.speed_edges_km_h`;
- ``backtest_km``: how wrong constant velocity would have been one hour ago on this vessel (the
  position at the origin predicted from the two hours before it); bins of
  :attr:`RadiusCalibration.backtest_edges_km`. Needs 2 h of history, else "unknown";
- the method that produced the forecast (``cnn-ppo`` or a fallback).

A cell with fewer than ``min_cell_n`` calibration errors uses its speed row, then the method's
overall radius; a vessel whose speed is unknown (a single fix, no SOG) and whose speed row has no
calibration data gets the conservative bound below. A method the table does not hold (e.g.
``dead-reckoning`` calibrated on data without SOG/COG), or a model sidecar without a table, gets
the *conservative bound*:
``MAX_STEP_KM * k + distance(point_k, origin)``, the farthest a vessel obeying the 30 kn limit can
be from the point after ``k`` hours (coverage 100 % for such vessels, but wide). The training side
(``training/evaluation/calibration.py``) builds the table; the service only reads it.

**Normalised radii (sidecar format version 2).** The table above transfers badly between waters: a
forecast in the same cell errs more on a US coastal route than in New York harbour. Version 2 adds,
per method, a *locally adaptive* (normalised) split-conformal radius (Papadopoulos et al. 2002; Lei
et al. 2018, section 5.2): the conformity score is ``error / scale(x)`` with ``scale(x) = floor_km +
evidence_k(x)``, the vessel's own evidence at horizon ``k`` read from the hourly history behind the
origin (:func:`evidence_km`; by default ``reach_straight``: the farthest it moved in any ``k`` hours
of its window, times one plus the window's straightness), and the radius is ``scale(x) * q_k`` with
``q_k`` the finite-sample conformal quantile of the calibration scores at horizon ``k``. The scale
has no fitted parameter (the fit can also pick among :data:`EVIDENCE`), so it cannot overfit, and
because it grows with how far this vessel has been moving, it carries from one region to another
better than a table of absolute radii. Where the evidence is missing (under ``min_history_h`` hours
of track: a single fix, a fallback vessel) the table applies, and the conservative bound where
nothing does; the normalised radius is never wider than that bound. A version-1 sidecar (no
``normalised``) is served exactly as before. Every row of radii is made non-decreasing in the
horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.core.ais import MAX_HORIZON_H, MAX_STEP_KM
from service.core.geodesy import (
    FloatArray,
    from_local_km,
    haversine_km,
    knots_to_km_per_h,
    to_local_km,
)
from service.core.kinematics import constant_velocity
from service.core.priors import straightness

#: Default speed bin edges (km/h of the last hour's move): stopped, slow, under way.
SPEED_EDGES_KM_H: Final = (1.0, 8.0)
#: Default back-test bin edges (km): constant velocity has been right, roughly right, wrong.
BACKTEST_EDGES_KM: Final = (0.5, 5.0)
#: Nominal coverage of ``radius90_km``.
COVERAGE: Final = 0.9
#: Sidecar radius format written by the current fit: 1 = the cell table only, 2 adds
#: ``normalised`` (a version-1 sidecar still loads and is served as before).
FORMAT_VERSION: Final = 2
#: The vessel evidence a normalised scale can be read from (:func:`evidence_km`).
Evidence = Literal["reach", "reach_1h_x_k", "move_rms", "cv_backtest_rms", "reach_straight"]
EVIDENCE: Final[tuple[Evidence, ...]] = (
    "reach",
    "reach_1h_x_k",
    "move_rms",
    "cv_backtest_rms",
    "reach_straight",
)
#: The evidence the fit uses by default, for every method (no selection): ``reach_straight``
#: since 2026-12-24 (34 of the 36 rotation x seed horizons within the 85-95 % bar with the
#: sidecar radius, 34 with the live recalibration, against 31 and 33 for ``reach`` on the same
#: rotation models; reports/calibration-straightness/README.md). ``reach`` before it.
DEFAULT_EVIDENCE: Final[tuple[Evidence, ...]] = ("reach_straight",)
#: Floor of the normalised scale (km): the order of an hourly interpolated position's noise, so a
#: vessel that has not moved at all gets a radius of ``q_k * floor`` rather than zero.
SCALE_FLOOR_KM: Final = 0.5
#: Fewest whole hours of continuous track the normalised radius needs (else the table).
MIN_EVIDENCE_H: Final = MAX_HORIZON_H + 1
#: Verified points per horizon the live recalibration reads (the most recent ones).
RECALIBRATION_WINDOW: Final = 1000
#: Fewest verified points of a horizon before the live recalibration scales its radii.
RECALIBRATION_MIN_N: Final = 50
#: Bounds of the live recalibration's multiplier (a guard: what the data asks for is served
#: within them).
RECALIBRATION_BOUNDS: Final = (0.25, 5.0)


def conformal_quantile(errors_km: npt.ArrayLike, coverage: float = COVERAGE) -> float | None:
    """The ``ceil((n + 1) * coverage)``-th smallest of ``n`` finite errors (None when that rank
    exceeds ``n``: too few errors for a finite radius at this coverage)."""
    e = np.sort(np.asarray(errors_km, np.float64))
    e = e[np.isfinite(e)]
    rank = math.ceil((e.size + 1) * coverage)
    return float(e[rank - 1]) if 1 <= rank <= e.size else None


def recalibration_multiplier(
    ratios: npt.ArrayLike,
    *,
    coverage: float = COVERAGE,
    min_n: int = RECALIBRATION_MIN_N,
    bounds: tuple[float, float] = RECALIBRATION_BOUNDS,
) -> float:
    """What the sidecar's radii of one horizon are scaled by on these waters: the conformal
    quantile of ``error / sidecar radius`` over the verified points given (split conformal on
    the deployment's own recent forecasts, the sidecar's radius as the score's scale), within
    ``bounds``; 1 (the sidecar) with fewer than ``min_n`` finite ratios."""
    r = np.asarray(ratios, np.float64)
    r = r[np.isfinite(r)]
    q = conformal_quantile(r, coverage) if r.size >= min_n else None
    return 1.0 if q is None else float(np.clip(q, bounds[0], bounds[1]))


def served_multipliers(
    multipliers: npt.ArrayLike, points: npt.ArrayLike, *, min_n: int = RECALIBRATION_MIN_N
) -> FloatArray:
    """``[H]`` the factors new forecasts' radii are served with, from each horizon's own
    :func:`recalibration_multiplier` and the verified points behind it: a horizon with
    ``min_n`` points keeps its own; one with fewer takes the widening of the nearest shorter
    horizon that has them (``max(1, m_j)``), never a narrowing. Points of a longer horizon come
    true later (a 4 h point four hours after the forecast, a 1 h point after one), and the
    sidecar's error on new waters shows at every horizon alike (``reports/calibration.md``: with
    US coastal held out it covers 90 % at 1 h and 72-83 % at 2-4 h), so a deployment whose 1-2 h
    points already show the radii too narrow widens its 3-4 h radii the same hours instead of
    waiting for their own; radii are only shrunk on a horizon's own evidence."""
    m = np.asarray(multipliers, np.float64).copy()
    n = np.asarray(points)
    widen = 1.0
    for k in range(m.size):
        if n[k] >= min_n:
            widen = max(1.0, float(m[k]))
        else:
            m[k] = widen
    return m


class MethodCalibration(BaseModel):
    """The radii of one method: overall, per speed bin and per (speed, back-test) cell.

    Every radius list holds one value per horizon 1..H (km), non-decreasing in the horizon; None
    marks a bin or cell with fewer than ``min_cell_n`` calibration errors. Index ``-1`` of each
    bin axis is the "unknown" bin (no speed, or under 2 h of history for the back-test).
    """

    model_config = ConfigDict(extra="forbid")

    n: int
    """Calibration errors (windows) behind the overall radius."""
    radius90_km: list[float]
    """Overall radius per horizon."""
    by_speed: list[list[float] | None]
    """``[speed bin][horizon]``."""
    by_cell: list[list[list[float] | None]]
    """``[speed bin][back-test bin][horizon]``."""
    n_by_cell: list[list[int]]
    """Calibration errors per cell."""


class NormalisedCalibration(BaseModel):
    """One method's normalised radius: ``q_k * (floor_km + evidence_k)`` per horizon ``k``."""

    model_config = ConfigDict(extra="forbid")

    evidence: Evidence
    """Which of :data:`EVIDENCE` the scale is read from."""
    floor_km: float = Field(default=SCALE_FLOOR_KM, gt=0)
    quantile: list[float]
    """``q_k`` per horizon 1..H: conformal quantile of error / scale on the calibration split."""
    n: int
    """Calibration errors (windows) behind the quantiles."""
    min_history_h: int = MIN_EVIDENCE_H
    """Fewest whole hours of continuous track behind the origin for the evidence to count."""
    mean_radius_km: list[float] = Field(default_factory=list)
    """Mean radius per horizon on the calibration split (sharpness; for the record)."""
    candidates_mean_radius_km: dict[str, float] = Field(default_factory=dict)
    """Mean radius over horizons of every evidence tried on the calibration windows."""
    candidates_cross_group_gap: dict[str, float] = Field(default_factory=dict)
    """Worst ``|coverage - nominal|`` of every evidence tried when fitted on all source files
    but one and tested on that one (the smallest was chosen; empty: one file, the sharpest)."""


class RadiusCalibration(BaseModel):
    """The conformal radius table a model sidecar carries (``ModelCard.calibration``)."""

    model_config = ConfigDict(extra="forbid")

    format_version: int = 1
    """1: the cell table only (sidecars before the normalised radius); 2: with ``normalised``."""
    coverage: float = Field(default=COVERAGE, gt=0, lt=1)
    speed_edges_km_h: list[float] = Field(default_factory=lambda: list(SPEED_EDGES_KM_H))
    backtest_edges_km: list[float] = Field(default_factory=lambda: list(BACKTEST_EDGES_KM))
    min_cell_n: int = 40
    """Fewest errors a bin or cell needs to get its own radius."""
    horizons_h: int = 4
    methods: dict[str, MethodCalibration]
    """By the API's method name (``cnn-ppo``, ``constant-velocity``, ``stay-put``, ...)."""
    source: dict[str, Any] = Field(default_factory=dict)
    """How it was made: windows, data manifest hash, command, code revision."""
    normalised: dict[str, NormalisedCalibration] = Field(default_factory=dict)
    """Format 2: the normalised radius by method; a method without one uses ``methods``."""

    def table_only(self) -> RadiusCalibration:
        """This calibration without the normalised radii (what a version-1 sidecar serves)."""
        return self.model_copy(update={"format_version": 1, "normalised": {}})


@dataclass(frozen=True)
class Situation:
    """What the radius depends on besides the method, per forecast ``[B]``; NaN = unknown."""

    speed_km_h: FloatArray
    backtest_km: FloatArray
    history_h: npt.NDArray[np.float64] | None = None
    """``[B]`` whole hours of continuous track behind each origin."""
    hist_lat_deg: FloatArray | None = None
    """``[B, S + 1]`` the hourly histories the evidence is read from (None: no evidence)."""
    hist_lon_deg: FloatArray | None = None
    evidence: dict[str, FloatArray] = field(default_factory=dict)
    """By :data:`EVIDENCE` name: ``[B, MAX_HORIZON_H]`` km (NaN where the history is too short);
    filled on first use by :meth:`evidence_for`."""

    def evidence_for(self, name: Evidence) -> FloatArray | None:
        """``[B, MAX_HORIZON_H]`` the evidence ``name`` (:func:`evidence_km`), computed once."""
        if name not in self.evidence:
            if self.hist_lat_deg is None or self.hist_lon_deg is None or self.history_h is None:
                return None
            self.evidence[name] = evidence_km(
                self.hist_lat_deg, self.hist_lon_deg, self.history_h, name
            )
        return self.evidence[name]


def situation_of(
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    history_h: npt.ArrayLike,
    sog_kn: npt.ArrayLike | None = None,
) -> Situation:
    """The situation of forecasts from hourly histories ``[B, S + 1]`` (oldest first, the last
    point is the origin) with ``history_h`` ``[B]`` real hours behind each origin, and the latest
    SOG ``[B]`` (kn, NaN when not reported) for vessels with under an hour of track."""
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))
    hist = np.atleast_1d(np.asarray(history_h, np.float64))
    b = lat.shape[0]
    speed = haversine_km(lat[:, -2], lon[:, -2], lat[:, -1], lon[:, -1])
    sog = np.full(b, np.nan) if sog_kn is None else np.asarray(sog_kn, np.float64)
    speed = np.where(hist >= 1, speed, knots_to_km_per_h(sog))
    backtest = np.full(b, np.nan)
    if lat.shape[1] >= 3:
        # Constant velocity from the two hours before the origin, predicting the origin.
        pred_lat, pred_lon = constant_velocity(lat[:, -3:-1], lon[:, -3:-1], 1)
        err = haversine_km(pred_lat[:, 0], pred_lon[:, 0], lat[:, -1], lon[:, -1])
        backtest = np.where(hist >= 2, err, np.nan)
    return Situation(
        speed_km_h=np.asarray(speed, np.float64),
        backtest_km=backtest,
        history_h=hist,
        hist_lat_deg=lat,
        hist_lon_deg=lon,
    )


def evidence_km(
    lat_hist_deg: FloatArray,
    lon_hist_deg: FloatArray,
    history_h: FloatArray,
    name: Evidence,
    horizons_h: int = MAX_HORIZON_H,
) -> FloatArray:
    """``[B, horizons_h]`` the vessel's own evidence of how far it may go in ``k`` hours, from
    the hourly points of its continuous history (the last ``history_h`` hours; NaN where too few):

    - ``reach``: the largest ``k``-hour displacement inside the window;
    - ``reach_1h_x_k``: ``k`` times the largest 1-hour displacement;
    - ``move_rms``: the RMS of the ``k``-hour displacements;
    - ``cv_backtest_rms``: the RMS over the window's earlier origins of how far constant velocity
      (from the hour before each) ended ``k`` hours later from where the vessel was;
    - ``reach_straight``: ``reach`` times one plus the window's straightness (chord over path,
      :func:`service.core.priors.straightness`, ~0 at rest): a vessel on passage errs in
      proportion to how far it goes, one that shuttles or works a reach less than its reach.
    """
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))
    if name == "reach_straight":
        reach = evidence_km(lat, lon, history_h, "reach", horizons_h)
        return np.asarray(reach * (1.0 + history_straightness(lat, lon, history_h))[:, None])
    t = lat.shape[1]
    first = (t - 1) - np.minimum(np.asarray(history_h, np.float64), t - 1)  # first valid index
    lead = 1 if name == "cv_backtest_rms" else 0  # CV needs the hour before its origin
    # Every (horizon k, back-test start) pair as one padded grid [K, P], read in one pass.
    ks = np.arange(1, horizons_h + 1)
    span = np.ones_like(ks) if name == "reach_1h_x_k" else ks
    width = max(t - 1 - lead, 1)
    start = np.broadcast_to(np.arange(width), (horizons_h, width))
    exists = start < (t - span - lead)[:, None]  # [K, P]
    start = np.where(exists, start, 0)
    a = np.minimum(start + lead, t - 1)
    c = np.minimum(a + span[:, None], t - 1)
    if name == "cv_backtest_rms":
        move_e, move_n = _moves(lat[:, start], lon[:, start], lat[:, a], lon[:, a])
        pred_lat, pred_lon = from_local_km(
            lat[:, a], lon[:, a], span[:, None] * move_e, span[:, None] * move_n
        )
        d = haversine_km(pred_lat, pred_lon, lat[:, c], lon[:, c])
    else:
        d = haversine_km(lat[:, a], lon[:, a], lat[:, c], lon[:, c])  # [B, K, P]
    valid = exists[None] & (start[None] >= first[:, None, None])
    with np.errstate(invalid="ignore"):
        if name in ("reach", "reach_1h_x_k"):
            v = np.max(np.where(valid, d, -np.inf), axis=2) * (ks / span)[None, :]
        else:
            v = np.sqrt(np.sum(np.where(valid, d**2, 0.0), axis=2) / np.maximum(valid.sum(2), 1))
    return np.asarray(np.where(valid.any(axis=2), v, np.nan), np.float64)


def history_straightness(
    lat_hist_deg: FloatArray, lon_hist_deg: FloatArray, history_h: npt.ArrayLike
) -> FloatArray:
    """``[B]`` :func:`service.core.priors.straightness` of each row over its own continuous
    history (the last ``history_h`` whole hours, at most the rows' length)."""
    hours = np.minimum(np.asarray(history_h, np.float64), lat_hist_deg.shape[1] - 1)
    hours = np.nan_to_num(hours).astype(np.int64)
    out = np.zeros(lat_hist_deg.shape[0])
    for h in np.unique(hours):
        rows = hours == h
        out[rows] = straightness(lat_hist_deg[rows], lon_hist_deg[rows], int(h))
    return out


def _moves(
    lat0: FloatArray, lon0: FloatArray, lat1: FloatArray, lon1: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(east, north) km of the moves from ``0`` to ``1`` in the frame tangent at ``0``."""
    return to_local_km(lat0, lon0, lat1, lon1)


def bin_index(values: FloatArray, edges: list[float]) -> npt.NDArray[np.int64]:
    """Bin of each value: 0..len(edges) by the edges, ``len(edges) + 1`` for NaN (unknown)."""
    idx = np.searchsorted(np.asarray(edges, np.float64), values, side="right").astype(np.int64)
    return np.where(np.isfinite(values), idx, len(edges) + 1)


def conservative_radius_km(
    lat_deg: FloatArray, lon_deg: FloatArray, origin_lat_deg: FloatArray, origin_lon_deg: FloatArray
) -> FloatArray:
    """``[B, H]``: MAX_STEP_KM * k + distance(point k, origin), the 30 kn bound."""
    k = np.arange(1, lat_deg.shape[1] + 1, dtype=np.float64)
    travel = haversine_km(origin_lat_deg[:, None], origin_lon_deg[:, None], lat_deg, lon_deg)
    return np.asarray(MAX_STEP_KM * k[None, :] + travel, np.float64)


def radius90_km(
    calibration: RadiusCalibration | None,
    method: str,
    situation: Situation,
    lat_deg: FloatArray,
    lon_deg: FloatArray,
    origin_lat_deg: FloatArray,
    origin_lon_deg: FloatArray,
    multiplier: FloatArray | None = None,
) -> FloatArray:
    """``[B, H]`` radii for forecasts ``lat_deg``/``lon_deg`` ``[B, H]`` of one ``method``.

    The normalised radius (format 2, at most the 30 kn bound) where the method has one and the
    vessel has its evidence; else cell, then speed row, then the method's overall radius; the
    conservative bound where the table has no such method, no table is given, or H exceeds the
    table's horizons. ``multiplier`` (``[>= H]``, per horizon: the live recalibration's,
    :mod:`service.recalibration`) scales the sidecar's radii, never past the 30 kn bound; the
    conservative bound itself is not scaled. Each row is made non-decreasing in the horizon.
    """
    h = lat_deg.shape[1]
    table = None if calibration is None else calibration.methods.get(method)
    if calibration is None or h > calibration.horizons_h:
        return conservative_radius_km(lat_deg, lon_deg, origin_lat_deg, origin_lon_deg)
    bound = conservative_radius_km(lat_deg, lon_deg, origin_lat_deg, origin_lon_deg)
    if table is None:
        out = bound.copy()
        calibrated = np.zeros(out.shape[0], bool)
    else:
        s_bin = bin_index(situation.speed_km_h, calibration.speed_edges_km_h)
        b_bin = bin_index(situation.backtest_km, calibration.backtest_edges_km)
        out = resolved_table(table, h)[s_bin, b_bin]
        calibrated = np.isfinite(out[:, 0])
        out[~calibrated] = bound[~calibrated]
    norm = calibration.normalised.get(method)
    if norm is not None:
        scaled = normalised_radius_km(norm, situation, h)
        ok = np.all(np.isfinite(scaled), axis=1)
        # Never wider than the 30 kn bound: a vessel within the limit cannot be farther.
        out[ok] = np.minimum(scaled[ok], bound[ok])
        calibrated |= ok
    if multiplier is not None and calibrated.any():
        m = np.asarray(multiplier[:h], np.float64)[None, :]
        out[calibrated] = np.minimum(out[calibrated] * m, bound[calibrated])
    return np.asarray(np.maximum.accumulate(out, axis=1), np.float64)


def normalised_radius_km(
    norm: NormalisedCalibration, situation: Situation, horizons_h: int
) -> FloatArray:
    """``[B, horizons_h]`` ``q_k * (floor + evidence_k)``; NaN rows where the evidence is
    missing, too short a history, or the calibration has fewer horizons."""
    b = situation.speed_km_h.shape[0]
    ev = situation.evidence_for(norm.evidence)
    if ev is None or ev.shape[1] < horizons_h or len(norm.quantile) < horizons_h:
        return np.full((b, horizons_h), np.nan)
    q = np.asarray(norm.quantile[:horizons_h], np.float64)
    out = q[None, :] * (norm.floor_km + ev[:, :horizons_h])
    if situation.history_h is not None:
        out[situation.history_h < norm.min_history_h] = np.nan
    return np.asarray(out, np.float64)


#: :func:`resolved_table` per (table object, horizons): the table is the loaded sidecar's and
#: never changes, so the forecast path builds it once instead of on every call (about 30 us).
_RESOLVED: dict[tuple[int, int], tuple[MethodCalibration, FloatArray]] = {}
_RESOLVED_MAX = 64


def resolved_table(table: MethodCalibration, horizons_h: int) -> FloatArray:
    """``[speed bin, back-test bin, horizon]`` radii with every thin cell filled from its speed
    row or the method's overall radius (the lookup order of :func:`radius90_km`); NaN in the
    unknown-speed row when it has no calibration data of its own (the conservative bound).
    Read-only and cached per table object (a table is not changed once loaded)."""
    key = (id(table), horizons_h)
    hit = _RESOLVED.get(key)
    if hit is not None and hit[0] is table:
        return hit[1]
    out = _resolve(table, horizons_h)
    out.setflags(write=False)
    if len(_RESOLVED) >= _RESOLVED_MAX:
        _RESOLVED.clear()
    _RESOLVED[key] = (table, out)
    return out


def _resolve(table: MethodCalibration, horizons_h: int) -> FloatArray:
    """:func:`resolved_table` uncached."""
    overall = table.radius90_km[:horizons_h]
    unknown = len(table.by_speed) - 1
    rows = []
    for s, cells in enumerate(table.by_cell):
        row = table.by_speed[s]
        if row is None and s == unknown:
            row = [float("nan")] * horizons_h
        rows.append([(c or row or overall)[:horizons_h] for c in cells])
    return np.asarray(rows, np.float64)
