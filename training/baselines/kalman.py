"""Constant-velocity Kalman filter on local kilometres over the hourly history.

State ``(east, north, v_east, v_north)`` in km and km/h in the plane tangent at the origin; the
filter starts from the first two history points (two-point initialisation) and takes the other
nine as measurements, then predicts ahead with the transition alone. Process noise is the
continuous white-noise acceleration model (Bar-Shalom, Li & Kirubarajan 2001, sec. 6.2.2) with
spectral density ``q`` km^2/h^3; measurement noise is ``r_km`` per axis. The forecast depends only
on ``q / r_km^2``, which :meth:`KalmanCV.fit` tunes on the training windows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import FloatArray, from_local_km
from training.baselines.base import local_history_km
from training.baselines.tuning import grid_search

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Candidate process-noise densities (km^2/h^3) for a measurement noise of 1 km.
Q_GRID = tuple(float(q) for q in np.logspace(-3, 3, 13))


def kalman_cv_forecast_km(
    east_km: FloatArray, north_km: FloatArray, steps: int, q: float, r_km: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """Filter ``[S, T]`` hourly (east, north) km tracks and predict ``steps`` hours ahead.

    Returns the predicted (east, north) km ``[S, steps]``. Both axes share one filter matrix
    (their models are identical and independent), so the update runs on ``[S, 2]`` states.
    """
    z = np.stack([np.asarray(east_km, np.float64), np.asarray(north_km, np.float64)], axis=-1)
    n_samples, n_points, _ = z.shape
    assert n_points >= 2, f"the Kalman filter needs at least 2 history points, got {n_points}"
    f = np.array([[1.0, 1.0], [0.0, 1.0]])
    q_mat = q * np.array([[1.0 / 3.0, 0.5], [0.5, 1.0]])
    r2 = r_km**2
    # Per axis, state (position, velocity) [S, 2 axes, 2]; covariance shared by both axes [2, 2].
    pos = z[:, 1, :]
    vel = z[:, 1, :] - z[:, 0, :]
    cov = np.array([[r2, r2], [r2, 2.0 * r2]])
    for k in range(2, n_points):
        pos, vel = pos + vel, vel
        cov = f @ cov @ f.T + q_mat
        gain = cov[:, 0] / (cov[0, 0] + r2)
        innov = z[:, k, :] - pos
        pos = pos + gain[0] * innov
        vel = vel + gain[1] * innov
        cov = cov - np.outer(gain, cov[0, :])
    hours = np.arange(1, steps + 1, dtype=np.float64)
    pred = pos[:, None, :] + hours[None, :, None] * vel[:, None, :]
    assert pred.shape == (n_samples, steps, 2)
    return pred[..., 0], pred[..., 1]


class KalmanCV:
    """Constant-velocity Kalman filter; process noise tuned on the training windows."""

    name = "Kalman CV"
    family = "statistical"

    def __init__(self, q: float = 1.0, r_km: float = 1.0) -> None:
        self.q = q
        """Process-noise spectral density (km^2/h^3)."""
        self.r_km = r_km
        """Measurement noise standard deviation per axis (km)."""
        self.tuning_scores: dict[str, float] = {}
        """Mean horizon RMSE (km) on the training windows of every candidate ``q``."""

    def fit(self, train: Windows) -> None:
        """Pick ``q`` from :data:`Q_GRID` by the mean 1-4 h distance RMSE on training windows."""
        self.q, self.tuning_scores = grid_search(
            [q * self.r_km**2 for q in Q_GRID], self._forecast_with, train
        )

    def _forecast_with(
        self, q: float, hist_lat: FloatArray, hist_lon: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return self._forecast(q, hist_lat, hist_lon, MAX_HORIZON_H)

    def _forecast(
        self, q: float, hist_lat: FloatArray, hist_lon: FloatArray, steps: int
    ) -> tuple[FloatArray, FloatArray]:
        east, north = local_history_km(hist_lat, hist_lon)
        pe, pn = kalman_cv_forecast_km(east, north, steps, q, self.r_km)
        return from_local_km(hist_lat[:, -1:], hist_lon[:, -1:], pe, pn)

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """Filtered state at the origin propagated ``steps`` hours (positions only, no SOG)."""
        return self._forecast(self.q, hist_lat_deg, hist_lon_deg, steps)
