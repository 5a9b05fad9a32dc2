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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.core.ais import MAX_STEP_KM
from service.core.geodesy import FloatArray, haversine_km, knots_to_km_per_h
from service.core.kinematics import constant_velocity

#: Default speed bin edges (km/h of the last hour's move): stopped, slow, under way.
SPEED_EDGES_KM_H: Final = (1.0, 8.0)
#: Default back-test bin edges (km): constant velocity has been right, roughly right, wrong.
BACKTEST_EDGES_KM: Final = (0.5, 5.0)
#: Nominal coverage of ``radius90_km``.
COVERAGE: Final = 0.9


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


class RadiusCalibration(BaseModel):
    """The conformal radius table a model sidecar carries (``ModelCard.calibration``)."""

    model_config = ConfigDict(extra="forbid")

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


@dataclass(frozen=True)
class Situation:
    """What the radius depends on besides the method, per forecast ``[B]``; NaN = unknown."""

    speed_km_h: FloatArray
    backtest_km: FloatArray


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
    return Situation(speed_km_h=np.asarray(speed, np.float64), backtest_km=backtest)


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
) -> FloatArray:
    """``[B, H]`` radii for forecasts ``lat_deg``/``lon_deg`` ``[B, H]`` of one ``method``.

    Cell, then speed row, then the method's overall radius; the conservative bound where the
    table has no such method, no table is given, or H exceeds the table's horizons.
    """
    h = lat_deg.shape[1]
    table = None if calibration is None else calibration.methods.get(method)
    if table is None or calibration is None or h > calibration.horizons_h:
        return conservative_radius_km(lat_deg, lon_deg, origin_lat_deg, origin_lon_deg)
    s_bin = bin_index(situation.speed_km_h, calibration.speed_edges_km_h)
    b_bin = bin_index(situation.backtest_km, calibration.backtest_edges_km)
    out = resolved_table(table, h)[s_bin, b_bin]
    unresolved = ~np.isfinite(out[:, 0])
    if unresolved.any():
        bound = conservative_radius_km(lat_deg, lon_deg, origin_lat_deg, origin_lon_deg)
        out[unresolved] = bound[unresolved]
    return np.asarray(out, np.float64)


def resolved_table(table: MethodCalibration, horizons_h: int) -> FloatArray:
    """``[speed bin, back-test bin, horizon]`` radii with every thin cell filled from its speed
    row or the method's overall radius (the lookup order of :func:`radius90_km`); NaN in the
    unknown-speed row when it has no calibration data of its own (the conservative bound)."""
    overall = table.radius90_km[:horizons_h]
    unknown = len(table.by_speed) - 1
    rows = []
    for s, cells in enumerate(table.by_cell):
        row = table.by_speed[s]
        if row is None and s == unknown:
            row = [float("nan")] * horizons_h
        rows.append([(c or row or overall)[:horizons_h] for c in cells])
    return np.asarray(rows, np.float64)
