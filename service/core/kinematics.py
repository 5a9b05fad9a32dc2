"""Kinematic forecasts a VTS operator already has: stay-put, constant velocity, dead reckoning.

They are the service's named fallbacks for vessels without enough history and the first baselines
every learnt model is judged against (training imports them from here).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from service.core.features import displacements_km
from service.core.geodesy import (
    FloatArray,
    destination,
    from_local_km,
    haversine_km,
    knots_to_km_per_h,
)


def stay_put(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, steps: int
) -> tuple[FloatArray, FloatArray]:
    """The latest positions ``[B]`` repeated for ``steps`` hours: ``[B, steps]`` each."""
    lat = np.atleast_1d(np.asarray(lat_deg, np.float64))
    lon = np.atleast_1d(np.asarray(lon_deg, np.float64))
    return np.repeat(lat[:, None], steps, axis=1), np.repeat(lon[:, None], steps, axis=1)


def constant_velocity(
    lat_hist_deg: npt.ArrayLike, lon_hist_deg: npt.ArrayLike, steps: int
) -> tuple[FloatArray, FloatArray]:
    """Repeat each window's last hourly move ``steps`` times from its latest position.

    ``lat_hist_deg``/``lon_hist_deg`` are ``[B, T]`` hourly positions (T >= 2), oldest first. The
    move is the (east, north) km of the last hour, re-applied in the frame of each new position.
    """
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))
    move = displacements_km(lat[:, -2:], lon[:, -2:])[:, -1, :]
    out_lat = np.empty((lat.shape[0], steps))
    out_lon = np.empty((lat.shape[0], steps))
    cur_lat, cur_lon = lat[:, -1], lon[:, -1]
    for k in range(steps):
        cur_lat, cur_lon = from_local_km(cur_lat, cur_lon, move[:, 0], move[:, 1])
        out_lat[:, k], out_lon[:, k] = cur_lat, cur_lon
    return out_lat, out_lon


def dead_reckoning(
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    sog_kn: npt.ArrayLike,
    cog_deg: npt.ArrayLike,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """Great-circle dead reckoning from the last reported SOG (kn) and COG (deg): ``[B, steps]``."""
    lat = np.atleast_1d(np.asarray(lat_deg, np.float64))
    lon = np.atleast_1d(np.asarray(lon_deg, np.float64))
    speed_km_h = knots_to_km_per_h(np.atleast_1d(np.asarray(sog_kn, np.float64)))
    cog = np.atleast_1d(np.asarray(cog_deg, np.float64))
    hours = np.arange(1, steps + 1, dtype=np.float64)
    return destination(lat[:, None], lon[:, None], cog[:, None], speed_km_h[:, None] * hours)


#: Most hours back the fallback's back-test looks (:func:`stay_put_backtests_better`).
FALLBACK_LOOKBACK_H = 3


def stay_put_backtests_better(
    lat_hist_deg: npt.ArrayLike, lon_hist_deg: npt.ArrayLike, history_h: npt.ArrayLike
) -> npt.NDArray[np.bool_]:
    """``[B]``: whether stay-put has been closer than constant velocity on each vessel's own track.

    For a vessel too new for the model, the fallback is chosen by the same evidence the model
    reads: for each lookback L = 1..min(3, history_h - 1) hours, constant velocity started L h ago
    (from the hour before it) and stay-put started L h ago are both scored against the position
    now; stay-put wins where its mean error is smaller. ``lat_hist_deg``/``lon_hist_deg`` are
    ``[B, T]`` hourly histories anchored at the origin (only the last ``history_h + 1`` points of
    each are read); a vessel with under 2 h of history has nothing to back-test (False).
    """
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))
    hours = np.minimum(np.asarray(history_h, np.int64).reshape(-1), lat.shape[1] - 1)
    err_cv = np.zeros(lat.shape[0])
    err_sp = np.zeros(lat.shape[0])
    for lookback in range(1, FALLBACK_LOOKBACK_H + 1):
        ok = hours >= lookback + 1
        if not ok.any():
            break
        start = lat.shape[1] - 1 - lookback
        cv_lat, cv_lon = constant_velocity(lat[:, : start + 1], lon[:, : start + 1], lookback)
        err_cv += np.where(
            ok, haversine_km(cv_lat[:, -1], cv_lon[:, -1], lat[:, -1], lon[:, -1]), 0
        )
        err_sp += np.where(
            ok, haversine_km(lat[:, start], lon[:, start], lat[:, -1], lon[:, -1]), 0
        )
    out: npt.NDArray[np.bool_] = (hours >= 2) & (err_sp < err_cv)
    return out
