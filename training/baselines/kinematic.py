"""The kinematic forecasts an operator already has, wrapped as :class:`Forecaster`\\ s.

They reuse :mod:`service.core.kinematics` (the service's fallbacks), so the evaluation scores
exactly
what the API would answer with. Nothing is fitted.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.core.geodesy import FloatArray
from service.core.kinematics import constant_velocity, dead_reckoning, stay_put

if TYPE_CHECKING:
    from training.data.dataset import Windows


class StayPut:
    """The vessel stays at its latest position."""

    name = "stay-put"
    family = "kinematic"

    def fit(self, train: Windows) -> None:
        """Nothing to learn."""

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The last history position repeated ``steps`` times."""
        return stay_put(hist_lat_deg[:, -1], hist_lon_deg[:, -1], steps)


class ConstantVelocity:
    """The last hour's displacement repeated (the CV prior of the feature matrix)."""

    name = "constant velocity"
    family = "kinematic"

    def fit(self, train: Windows) -> None:
        """Nothing to learn."""

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """See :func:`service.core.kinematics.constant_velocity`."""
        return constant_velocity(hist_lat_deg, hist_lon_deg, steps)


class DeadReckoning:
    """Great-circle dead reckoning from the last reported SOG/COG.

    Where a sample has no SOG or COG (the tracktable files carry positions only) the forecast is
    NaN, and the evaluation reports the method as not applicable instead of scoring a subset.
    """

    name = "dead reckoning"
    family = "kinematic"

    def fit(self, train: Windows) -> None:
        """Nothing to learn."""

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """See :func:`service.core.kinematics.dead_reckoning`; NaN rows where SOG or COG is NaN."""
        sog = np.asarray(sog_kn, np.float64)
        cog = np.asarray(cog_deg, np.float64)
        known = np.isfinite(sog) & np.isfinite(cog)
        lat = np.full((len(sog), steps), np.nan)
        lon = np.full((len(sog), steps), np.nan)
        if known.any():
            lat[known], lon[known] = dead_reckoning(
                hist_lat_deg[known, -1], hist_lon_deg[known, -1], sog[known], cog[known], steps
            )
        return lat, lon
