"""The three kinematic priors and the vessel's own evidence of which one has been working.

Everything here is computed from two things any track gives, online or offline:

- the hourly history ``[S, T]`` (T >= 5) anchored at the origin (``service.core.resample``), and
- the *lead* positions ``[S, LEADS]``: the track at ``origin - L h - LEAD_S`` for L = 0..3, so
  that the velocity "from the last 15 minutes of fixes" is known at the origin and at each of the
  three earlier hours (the chord of the linearly interpolated fixes, :func:`lead_times_s`).

The priors (:func:`prior_forecasts`): constant velocity (the last hour's move repeated), dead
reckoning from the current velocity (great-circle motion at the speed and course of the last
15 minutes, or the reported SOG/COG where it is known and plausible), stay-put. The back-test
(:func:`backtest_errors_km`) starts each prior 1, 2 and 3 h before the origin from what was known
then and measures how far it ends from where the vessel is now. :func:`gate_features` packs the
13 scalars of the prior gate (issue 8): two speeds, 3 h and 10 h straightness, and the nine
back-test errors.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from service.core.ais import MAX_SOG_KN, STEP_S
from service.core.geodesy import (
    FloatArray,
    bearing_deg,
    destination,
    haversine_km,
    knots_to_km_per_h,
    to_local_km,
)
from service.core.kinematics import constant_velocity

#: Span of fixes the current velocity is taken over (s).
LEAD_S: Final = 900
#: Hours before the origin at which the back-test starts each prior.
LOOKBACKS_H: Final = (1, 2, 3)
#: Lead positions per sample: at the origin and at each lookback.
LEADS: Final = 1 + len(LOOKBACKS_H)
#: Names of the priors, in the order of every ``[..., 3, ...]`` axis here.
PRIORS: Final = ("constant velocity", "dead reckoning", "stay-put")
#: Number of :func:`gate_features` columns.
N_GATE_FEATURES: Final = 4 + len(PRIORS) * len(LOOKBACKS_H)
#: Names of the :func:`gate_features` columns.
GATE_FEATURE_NAMES: Final = (
    "log1p last-hour speed km/h",
    "log1p 15-min fix speed km/h",
    "straightness 3 h",
    "straightness 10 h",
    *(f"log1p back-test km {p} from -{h} h" for p in PRIORS for h in LOOKBACKS_H),
)
#: Path length added to a straightness's denominator (km), so a vessel at rest scores ~0.
STRAIGHTNESS_SLACK_KM: Final = 0.5


def lead_times_s(origin_s: npt.ArrayLike) -> FloatArray:
    """``[S, LEADS]`` times of the lead positions of origins ``[S]`` (epoch s)."""
    origin = np.asarray(origin_s, np.float64).reshape(-1, 1)
    hours = np.array((0, *LOOKBACKS_H), np.float64)
    return np.asarray(origin - STEP_S * hours[None, :] - LEAD_S, np.float64)


def fix_velocity(
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    lead_lat_deg: npt.ArrayLike,
    lead_lon_deg: npt.ArrayLike,
    lead_s: float = LEAD_S,
) -> tuple[FloatArray, FloatArray]:
    """Speed (kn) and course (deg) of the move from the lead positions to the positions."""
    dist = haversine_km(lead_lat_deg, lead_lon_deg, lat_deg, lon_deg)
    speed_kn = np.asarray(dist / (lead_s / 3600.0) / knots_to_km_per_h(1.0), np.float64)
    course = np.asarray(bearing_deg(lead_lat_deg, lead_lon_deg, lat_deg, lon_deg), np.float64)
    return speed_kn, course


def current_velocity(
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    lead_lat_deg: npt.ArrayLike,
    lead_lon_deg: npt.ArrayLike,
    sog_kn: npt.ArrayLike | None = None,
    cog_deg: npt.ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Speed (kn) and course (deg) now: the reported SOG/COG where both are finite and the
    speed is at most 30 kn, else the fixes' velocity over the last 15 minutes."""
    speed, course = fix_velocity(lat_deg, lon_deg, lead_lat_deg, lead_lon_deg)
    if sog_kn is None or cog_deg is None:
        return speed, course
    sog = np.broadcast_to(np.asarray(sog_kn, np.float64), speed.shape)
    cog = np.broadcast_to(np.asarray(cog_deg, np.float64), speed.shape)
    ok = np.isfinite(sog) & np.isfinite(cog) & (sog >= 0) & (sog <= MAX_SOG_KN)
    return np.where(ok, sog, speed), np.where(ok, cog, course)


def dead_reckon(
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    speed_kn: npt.ArrayLike,
    course_deg: npt.ArrayLike,
    hours: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Great-circle positions ``[S, H]`` after ``hours`` ``[H]`` at speed and course ``[S]``."""
    lat = np.asarray(lat_deg, np.float64).reshape(-1, 1)
    lon = np.asarray(lon_deg, np.float64).reshape(-1, 1)
    km_h = knots_to_km_per_h(np.asarray(speed_kn, np.float64)).reshape(-1, 1)
    course = np.asarray(course_deg, np.float64).reshape(-1, 1)
    h = np.asarray(hours, np.float64).reshape(1, -1)
    return destination(lat, lon, course, km_h * h)


def prior_forecasts(
    hist_lat_deg: npt.ArrayLike,
    hist_lon_deg: npt.ArrayLike,
    speed_kn: npt.ArrayLike,
    course_deg: npt.ArrayLike,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """Positions ``[S, 3, steps]`` (lat, lon) of the three priors (order :data:`PRIORS`) after
    hourly histories ``[S, T]``; dead reckoning at ``speed_kn``/``course_deg`` ``[S]``."""
    lat = np.atleast_2d(np.asarray(hist_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(hist_lon_deg, np.float64))
    cv_lat, cv_lon = constant_velocity(lat, lon, steps)
    dr_lat, dr_lon = dead_reckon(
        lat[:, -1], lon[:, -1], speed_kn, course_deg, np.arange(1, steps + 1)
    )
    sp_lat = np.repeat(lat[:, -1:], steps, axis=1)
    sp_lon = np.repeat(lon[:, -1:], steps, axis=1)
    return np.stack([cv_lat, dr_lat, sp_lat], axis=1), np.stack([cv_lon, dr_lon, sp_lon], axis=1)


def backtest_errors_km(
    hist_lat_deg: npt.ArrayLike,
    hist_lon_deg: npt.ArrayLike,
    lead_lat_deg: npt.ArrayLike,
    lead_lon_deg: npt.ArrayLike,
) -> FloatArray:
    """``[S, 3, len(LOOKBACKS_H)]`` distance (km) between where each prior, started L hours
    before the origin from what was known then, puts the vessel at the origin, and the origin.

    Constant velocity uses the hour before ``origin - L``; dead reckoning the fixes' velocity
    over the 15 minutes before it (lead column L); stay-put holds the position at ``origin - L``.
    """
    lat = np.atleast_2d(np.asarray(hist_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(hist_lon_deg, np.float64))
    lead_lat = np.atleast_2d(np.asarray(lead_lat_deg, np.float64))
    lead_lon = np.atleast_2d(np.asarray(lead_lon_deg, np.float64))
    assert lat.shape[1] >= max(LOOKBACKS_H) + 2, f"history too short: {lat.shape}"
    assert lead_lat.shape[1] == LEADS, f"lead positions must be [S, {LEADS}], got {lead_lat.shape}"
    out = np.empty((lat.shape[0], len(PRIORS), len(LOOKBACKS_H)))
    end_lat, end_lon = lat[:, -1], lon[:, -1]
    for j, back in enumerate(LOOKBACKS_H):
        past_lat, past_lon = lat[:, : lat.shape[1] - back], lon[:, : lon.shape[1] - back]
        speed, course = fix_velocity(
            past_lat[:, -1], past_lon[:, -1], lead_lat[:, 1 + j], lead_lon[:, 1 + j]
        )
        p_lat, p_lon = prior_forecasts(past_lat, past_lon, speed, course, back)
        out[:, :, j] = haversine_km(
            p_lat[:, :, -1], p_lon[:, :, -1], end_lat[:, None], end_lon[:, None]
        )
    return out


def straightness(
    hist_lat_deg: npt.ArrayLike, hist_lon_deg: npt.ArrayLike, hours: int
) -> FloatArray:
    """``[S]`` chord over path of the last ``hours`` hourly moves (1: straight; ~0 at rest)."""
    lat = np.atleast_2d(np.asarray(hist_lat_deg, np.float64))[:, -hours - 1 :]
    lon = np.atleast_2d(np.asarray(hist_lon_deg, np.float64))[:, -hours - 1 :]
    path = haversine_km(lat[:, :-1], lon[:, :-1], lat[:, 1:], lon[:, 1:]).sum(axis=1)
    chord = haversine_km(lat[:, 0], lon[:, 0], lat[:, -1], lon[:, -1])
    return np.asarray(chord / (path + STRAIGHTNESS_SLACK_KM), np.float64)


def gate_features(
    hist_lat_deg: npt.ArrayLike,
    hist_lon_deg: npt.ArrayLike,
    lead_lat_deg: npt.ArrayLike,
    lead_lon_deg: npt.ArrayLike,
) -> FloatArray:
    """``[S, 13]`` the prior gate's inputs (:data:`GATE_FEATURE_NAMES`), NaN-free."""
    lat = np.atleast_2d(np.asarray(hist_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(hist_lon_deg, np.float64))
    lead_lat = np.atleast_2d(np.asarray(lead_lat_deg, np.float64))
    lead_lon = np.atleast_2d(np.asarray(lead_lon_deg, np.float64))
    last_hour = haversine_km(lat[:, -2], lon[:, -2], lat[:, -1], lon[:, -1])
    fix_kn, _ = fix_velocity(lat[:, -1], lon[:, -1], lead_lat[:, 0], lead_lon[:, 0])
    columns = [
        np.log1p(last_hour),
        np.log1p(knots_to_km_per_h(fix_kn)),
        straightness(lat, lon, 3),
        straightness(lat, lon, min(10, lat.shape[1] - 1)),
    ]
    errors = backtest_errors_km(lat, lon, lead_lat, lead_lon).reshape(lat.shape[0], -1)
    feats = np.concatenate([np.stack(columns, axis=1), np.log1p(errors)], axis=1)
    assert feats.shape[1] == N_GATE_FEATURES
    return np.asarray(np.nan_to_num(feats, nan=0.0, posinf=0.0, neginf=0.0), np.float64)


def local_km(
    lat0_deg: npt.ArrayLike, lon0_deg: npt.ArrayLike, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike
) -> FloatArray:
    """``[..., 2]`` (east, north) km of positions in the frame tangent at origins ``[S]``
    (broadcast over the trailing axes of ``lat_deg``)."""
    lat = np.asarray(lat_deg, np.float64)
    shape = (-1,) + (1,) * (lat.ndim - 1)
    lat0 = np.asarray(lat0_deg, np.float64).reshape(shape)
    lon0 = np.asarray(lon0_deg, np.float64).reshape(shape)
    east, north = to_local_km(lat0, lon0, lat, np.asarray(lon_deg, np.float64))
    return np.stack([east, north], axis=-1)
