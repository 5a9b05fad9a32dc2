"""Grey model GM(1,1) after cubic-spline interpolation, per local-km axis.

The last ``points`` hourly positions (plane tangent at the origin) are interpolated by a cubic
spline onto ``sub`` points per hour, shifted to be positive (GM(1,1) models a positive sequence:
``x - min(x) + shift_km``), and each axis is modelled as GM(1,1) (Deng 1982; Liu & Lin, *Grey
Systems*, 2010, ch. 7): with the accumulated sequence ``x1 = cumsum(x0)`` and background values
``z1(k) = (x1(k) + x1(k-1)) / 2``, least squares on ``x0(k) + a z1(k) = b`` gives the
development coefficient ``a`` and grey input ``b``, and the time response
``x0_hat(k + 1) = (1 - e^a) (x0(1) - b / a) e^(-a k)`` extrapolates the sequence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import CubicSpline

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.geodesy import FloatArray, from_local_km
from training.baselines.base import local_history_km
from training.baselines.tuning import grid_search

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Candidate (points, sub-samples per hour, shift km).
GRID = tuple(
    (m, sub, shift)
    for m in (4, 6, 8, HISTORY_STEPS + 1)
    for sub in (1, 4)
    for shift in (1.0, 10.0, 100.0, 1000.0)
)


def gm11_fit(x0: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Development coefficient ``a`` and grey input ``b`` ``[S]`` of positive sequences."""
    x = np.asarray(x0, np.float64)
    assert x.shape[1] >= 3, f"GM(1,1) needs at least 3 values, got {x.shape[1]}"
    x1 = np.cumsum(x, axis=1)
    z1 = 0.5 * (x1[:, 1:] + x1[:, :-1])
    y = x[:, 1:]
    # Normal equations of y = -a z1 + b, per sample.
    n = z1.shape[1]
    sz, szz = z1.sum(axis=1), (z1 * z1).sum(axis=1)
    sy, szy = y.sum(axis=1), (z1 * y).sum(axis=1)
    det = n * szz - sz * sz
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    slope = (n * szy - sz * sy) / det
    intercept = (sy - slope * sz) / n
    return -slope, intercept


def gm11_forecast(x0: FloatArray, steps: int) -> FloatArray:
    """The next ``steps`` values ``[S, steps]`` of positive sequences ``[S, n]`` by GM(1,1)."""
    x = np.asarray(x0, np.float64)
    a, b = gm11_fit(x)
    n = x.shape[1]
    k = np.arange(n, n + steps, dtype=np.float64)[None, :]
    a_col, b_col, first = a[:, None], b[:, None], x[:, :1]
    # (1 - e^a)(x0(1) - b/a) e^{-ak} = (b - a x0(1)) * expm1(a)/a * e^{-ak}, stable as a -> 0.
    small = np.abs(a_col) < 1e-9
    ratio = np.where(small, 1.0 + a_col / 2.0, np.expm1(a_col) / np.where(small, 1.0, a_col))
    return np.asarray((b_col - a_col * first) * ratio * np.exp(-a_col * k), np.float64)


def grey_forecast_km(
    values_km: FloatArray, steps: int, points: int, sub: int, shift_km: float
) -> FloatArray:
    """GM(1,1) forecast ``[S, steps]`` (km, hourly) of the last ``points`` hourly values
    ``[S, T]`` after cubic-spline interpolation onto ``sub`` values per hour."""
    values = np.asarray(values_km, np.float64)[:, -points:]
    t = np.arange(points, dtype=np.float64)
    if sub > 1:
        fine_t = np.arange((points - 1) * sub + 1, dtype=np.float64) / sub
        fine = CubicSpline(t, values, axis=1)(fine_t)
    else:
        fine = values
    offset = fine.min(axis=1, keepdims=True) - shift_km
    pred = gm11_forecast(fine - offset, steps * sub)
    return np.asarray(pred[:, sub - 1 :: sub] + offset, np.float64)


class GreyGM11:
    """GM(1,1) after spline interpolation; span, sub-sampling and shift tuned on training."""

    name = "grey GM(1,1)"
    family = "statistical"

    def __init__(self, points: int = HISTORY_STEPS + 1, sub: int = 4, shift_km: float = 100.0):
        self.points = points
        """Latest hourly positions modelled."""
        self.sub = sub
        """Spline values per hour fed to GM(1,1)."""
        self.shift_km = shift_km
        """Distance (km) the sequence's minimum is lifted to, keeping it positive."""
        self.tuning_scores: dict[str, float] = {}
        """Mean horizon RMSE (km) on the training windows of every candidate."""

    def fit(self, train: Windows) -> None:
        """Pick (points, sub, shift_km) from :data:`GRID` by the mean 1-4 h distance RMSE."""
        (self.points, self.sub, self.shift_km), self.tuning_scores = grid_search(
            GRID,
            lambda c, la, lo: self._forecast(c, la, lo, MAX_HORIZON_H),
            train,
        )

    def _forecast(
        self,
        params: tuple[int, int, float],
        hist_lat: FloatArray,
        hist_lon: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        points, sub, shift = params
        east, north = local_history_km(hist_lat, hist_lon)
        pe = grey_forecast_km(east, steps, points, sub, shift)
        pn = grey_forecast_km(north, steps, points, sub, shift)
        return from_local_km(hist_lat[:, -1:], hist_lon[:, -1:], pe, pn)

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """GM(1,1) extrapolation of each axis ``steps`` hours past the origin."""
        return self._forecast(
            (self.points, self.sub, self.shift_km), hist_lat_deg, hist_lon_deg, steps
        )
