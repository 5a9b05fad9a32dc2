"""Linear interpolation of a track at chosen times, and the hourly history window of one vessel.

Training (hourly resampling of voyages) and the service (the window anchored at a vessel's latest
report) both take positions at arbitrary times from the same function, so a forecast served online
sees exactly the positions a model saw in training.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.core.ais import HISTORY_SLACK_S, HISTORY_STEPS, STEP_S, VOYAGE_GAP_S
from service.core.geodesy import FloatArray, unwrap_lon_deg, wrap_lon_deg


def interp_track(
    t_s: npt.ArrayLike, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, tq_s: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Positions at times ``tq_s`` by linear interpolation of a track sorted by time.

    Longitude is unwrapped before interpolating, so a segment that crosses the antimeridian is
    interpolated along the short way. Query times outside the track are clamped to its ends.
    """
    t = np.asarray(t_s, np.float64)
    tq = np.asarray(tq_s, np.float64)
    lat = np.interp(tq, t, np.asarray(lat_deg, np.float64))
    lon = wrap_lon_deg(np.interp(tq, t, unwrap_lon_deg(lon_deg)))
    return lat, lon


def continuous_since_s(t_s: npt.ArrayLike, max_gap_s: float = VOYAGE_GAP_S) -> float:
    """Earliest time from which the sorted report times ``t_s`` have no gap above ``max_gap_s``."""
    t = np.asarray(t_s, np.float64)
    if t.size == 0:
        raise ValueError("continuous_since_s needs at least one report time")
    gaps = np.flatnonzero(np.diff(t) > max_gap_s)
    return float(t[gaps[-1] + 1]) if gaps.size else float(t[0])


@dataclass(frozen=True)
class HourlyHistory:
    """The hourly positions ending at a vessel's latest report, oldest first."""

    #: Epoch seconds of each hourly point; the last is the latest report time (the origin).
    t_s: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    #: Whole hours of continuous track (no gap above 1 h) behind the origin, at most ``steps``.
    history_h: int


def hourly_history(
    t_s: npt.ArrayLike,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    steps: int = HISTORY_STEPS,
    max_gap_s: float = VOYAGE_GAP_S,
) -> HourlyHistory:
    """The ``steps + 1`` hourly points anchored at the latest report of a sorted track.

    Points the continuous track does not reach are still filled (clamped to its first fix), and
    ``history_h`` says how many whole hours are real, up to :data:`service.core.ais.HISTORY_SLACK_S`
    missing at the start (the window store's slot): a model needs ``history_h == steps``.
    """
    t = np.asarray(t_s, np.float64)
    t_last = float(t[-1])
    since = continuous_since_s(t, max_gap_s)
    history_h = min(steps, int(np.floor((t_last - since + HISTORY_SLACK_S) / STEP_S + 1e-9)))
    tq = t_last - STEP_S * np.arange(steps, -1, -1, dtype=np.float64)
    keep = t >= since
    lat, lon = interp_track(
        t[keep], np.asarray(lat_deg, np.float64)[keep], np.asarray(lon_deg, np.float64)[keep], tq
    )
    return HourlyHistory(t_s=tq, lat_deg=lat, lon_deg=lon, history_h=history_h)
