"""The one interface every forecasting method in the evaluation implements, and its helpers.

A :class:`Forecaster` is fitted once on training windows and then forecasts ``steps`` hourly
positions after each history of ``HISTORY_STEPS + 1`` hourly positions. Methods that predict one
hour at a time (the learnt ones) are rolled out autoregressively: each predicted position joins
the window, exactly as :func:`service.core.rollout.rollout` does for CNN-PPO.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from service.core.ais import HISTORY_STEPS
from service.core.features import (
    FeatureConfig,
    displacements_km,
    encode_target,
    features_from_displacements,
)
from service.core.geodesy import FloatArray, to_local_km

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Column of the origin (the latest history point) in a dataset window.
ORIGIN = HISTORY_STEPS


@runtime_checkable
class Forecaster(Protocol):
    """A trajectory-forecasting method: fitted on training windows, then asked for forecasts."""

    name: str
    """Short name used in tables and figures (``"constant velocity"``)."""
    family: str
    """``"kinematic"``, ``"statistical"`` or ``"neural"`` (training time and latency are reported
    for neural ones)."""

    def fit(self, train: Windows) -> None:
        """Learn or tune everything the method needs from training windows."""

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """``steps`` hourly positions ``(lat [S, steps], lon [S, steps])`` after histories
        ``[S, HISTORY_STEPS + 1]`` (deg, oldest first); ``sog_kn``/``cog_deg`` ``[S]`` are the
        last reported speed (kn) and course (deg), NaN where unknown."""
        ...


def history(windows: Windows) -> tuple[FloatArray, FloatArray]:
    """The ``[S, 11]`` history latitudes and longitudes of dataset windows (deg)."""
    return windows.lat[:, : ORIGIN + 1], windows.lon[:, : ORIGIN + 1]


def future(windows: Windows, steps: int) -> tuple[FloatArray, FloatArray]:
    """The ``[S, steps]`` true future latitudes and longitudes (deg; NaN past a voyage's end)."""
    return windows.lat[:, ORIGIN + 1 : ORIGIN + 1 + steps], windows.lon[
        :, ORIGIN + 1 : ORIGIN + 1 + steps
    ]


def one_step_targets(
    windows: Windows, config: FeatureConfig, chunk: int = 2048
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Hourly (east, north) km displacements ``[S, 10, 2]`` of the windows' histories and the
    action ``[S, 2]`` (km, window frame) that reaches the true next hourly position.

    This is the supervised target every learnt baseline is trained on: the same
    :func:`service.core.features.encode_target` the supervised CNN and CNN-PPO use. States are built
    in chunks so that the rasters of all windows never sit in memory at once.
    """
    lat, lon = history(windows)
    disp_en = displacements_km(lat, lon)
    east, north = to_local_km(
        lat[:, -1], lon[:, -1], windows.lat[:, ORIGIN + 1], windows.lon[:, ORIGIN + 1]
    )
    move_en = np.stack([east, north], axis=-1)
    target = np.empty_like(move_en)
    for lo in range(0, len(move_en), chunk):
        batch = features_from_displacements(disp_en[lo : lo + chunk], config)
        target[lo : lo + chunk] = encode_target(batch, move_en[lo : lo + chunk])
    return disp_en, target


def local_history_km(
    hist_lat_deg: FloatArray, hist_lon_deg: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(east, north) km ``[S, T]`` of every history point in the frame tangent at the origin."""
    lat = np.asarray(hist_lat_deg, np.float64)
    lon = np.asarray(hist_lon_deg, np.float64)
    return to_local_km(lat[:, -1:], lon[:, -1:], lat, lon)
