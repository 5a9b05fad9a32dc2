"""Polynomial fitting extrapolation: a least-squares polynomial in time per local-km axis.

The last ``points`` hourly positions, in the plane tangent at the origin, are fitted by a
polynomial of ``degree`` in time (hours) for east and north separately, and the polynomials are
evaluated 1..steps hours past the origin. The fit is one pseudo-inverse shared by every sample
(the sample times are the same), so it is fully vectorised.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.geodesy import FloatArray, from_local_km
from training.baselines.base import local_history_km
from training.baselines.tuning import grid_search

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Candidate (degree, points) pairs: degrees 1-3 over the last 3..11 hourly positions.
GRID = tuple((d, m) for d in (1, 2, 3) for m in range(d + 2, HISTORY_STEPS + 2))


def polynomial_forecast_km(
    values_km: FloatArray, steps: int, degree: int, points: int
) -> FloatArray:
    """Extrapolate ``[S, T]`` hourly values (km) with a degree-``degree`` least-squares fit to
    the last ``points`` of them; returns ``[S, steps]``."""
    values = np.asarray(values_km, np.float64)
    assert degree + 1 <= points <= values.shape[1], (
        f"need degree + 1 <= points <= {values.shape[1]}, got degree {degree}, points {points}"
    )
    t_fit = np.arange(-points + 1, 1, dtype=np.float64)
    t_out = np.arange(1, steps + 1, dtype=np.float64)
    basis_fit = np.vander(t_fit, degree + 1, increasing=True)
    basis_out = np.vander(t_out, degree + 1, increasing=True)
    # [steps, points]: forecast = basis_out @ pinv(basis_fit) @ y
    weights = basis_out @ np.linalg.pinv(basis_fit)
    return np.asarray(values[:, -points:] @ weights.T, np.float64)


class PolynomialExtrapolation:
    """Least-squares polynomial extrapolation; degree and fitted span tuned on training windows."""

    name = "polynomial"
    family = "statistical"

    def __init__(self, degree: int = 1, points: int = 3) -> None:
        self.degree = degree
        """Polynomial degree in time."""
        self.points = points
        """Latest hourly positions the polynomial is fitted to."""
        self.tuning_scores: dict[str, float] = {}
        """Mean horizon RMSE (km) on the training windows of every (degree, points)."""

    def fit(self, train: Windows) -> None:
        """Pick (degree, points) from :data:`GRID` by the mean 1-4 h distance RMSE."""
        (self.degree, self.points), self.tuning_scores = grid_search(
            GRID,
            lambda c, la, lo: self._forecast(c[0], c[1], la, lo, MAX_HORIZON_H),
            train,
        )

    def _forecast(
        self, degree: int, points: int, hist_lat: FloatArray, hist_lon: FloatArray, steps: int
    ) -> tuple[FloatArray, FloatArray]:
        east, north = local_history_km(hist_lat, hist_lon)
        pe = polynomial_forecast_km(east, steps, degree, points)
        pn = polynomial_forecast_km(north, steps, degree, points)
        return from_local_km(hist_lat[:, -1:], hist_lon[:, -1:], pe, pn)

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The fitted polynomials evaluated 1..steps hours past the origin."""
        return self._forecast(self.degree, self.points, hist_lat_deg, hist_lon_deg, steps)
