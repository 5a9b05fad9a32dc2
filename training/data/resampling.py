"""Resampling voyages onto a regular time grid, the values of the paper's 1 s -> 1 min -> 1 h chain.

The paper interpolates each voyage linearly to 1 s, then keeps the values at whole minutes, then
at whole hours. Sampling a piecewise-linear curve at a subset of its times gives the same values as
interpolating the original fixes there directly, so this module computes them directly and
vectorised, for all voyages at once, without one row per second:

* the minute grid of a voyage is every whole minute (epoch s divisible by 60) from its first fix
  to its last;
* lat/lon are interpolated linearly between the bracketing fixes, longitude along the short way
  across the antimeridian (the semantics of :func:`service.core.resample.interp_track`);
* SOG is interpolated linearly and COG as an angle (along the smaller turn, so 350 deg -> 10 deg
  passes 0 deg), both between the nearest fixes that have a value; before the first or after the
  last such fix the value is held; a voyage with no value gets NaN;
* categorical codes (vessel type, navigational status) are forward-filled: the last known value at
  or before the grid time (-1 when none is known yet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from training.data.cleaning import Fixes
from training.data.voyages import Voyages

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
CodeArray = npt.NDArray[np.int16]

#: Seconds between two points of the paper's middle grid.
MINUTE_S = 60


@dataclass(frozen=True)
class Resampled:
    """Grid points of several voyages, sorted by (voyage, t_s)."""

    voyage: IntArray
    """Position of the point's voyage in the :class:`~training.data.voyages.Voyages` resampled."""
    t_s: IntArray
    lat: FloatArray
    lon: FloatArray
    sog_kn: FloatArray
    cog_deg: FloatArray
    vessel_type: CodeArray
    nav_status: CodeArray
    n_points: IntArray
    """Grid points per voyage (0 for a voyage that spans no grid time)."""

    def __len__(self) -> int:
        return int(self.t_s.size)


def concat_ranges(start: IntArray, stop: IntArray) -> IntArray:
    """Concatenation of ``arange(start[i], stop[i])`` for all i, vectorised."""
    lengths = stop - start
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.repeat(start - np.concatenate(([0], np.cumsum(lengths)[:-1])), lengths)
    return np.asarray(np.arange(total, dtype=np.int64) + offsets, np.int64)


def _fill_unknown(
    values: FloatArray,
    t_local: IntArray,
    first_row: IntArray,
    last_row: IntArray,
    angle_period: float | None,
) -> FloatArray:
    """NaN values of fix rows replaced by the linear interpolation (in time) of the nearest
    known values of the same voyage, or the nearest one at a voyage's ends; NaN if none.

    Interpolating the filled rows then gives exactly the line between the known values around a
    grid time, so every grid time sees the nearest fixes that have a value.
    """
    valid = ~np.isnan(values)
    if valid.all() or not valid.any():
        return values
    n = values.size
    rows = np.arange(n)
    prev = np.maximum.accumulate(np.where(valid, rows, -1))
    nxt = np.minimum.accumulate(np.where(valid, rows, n)[::-1])[::-1]
    miss = np.flatnonzero(~valid)
    p, q = prev[miss], nxt[miss]
    has_p = p >= first_row[miss]
    has_q = q <= last_row[miss]
    p_c, q_c = np.clip(p, 0, n - 1), np.clip(q, 0, n - 1)
    vp, vq = values[p_c], values[q_c]
    step = vq - vp
    if angle_period is not None:
        half = angle_period / 2.0
        step = (step + half) % angle_period - half
    span = (t_local[q_c] - t_local[p_c]).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, (t_local[miss] - t_local[p_c]) / span, 0.0)
    both = vp + w * step
    filled = np.where(has_p & has_q, both, np.where(has_p, vp, np.where(has_q, vq, np.nan)))
    out = values.copy()
    out[miss] = filled
    return out


def _forward_fill_codes(codes: CodeArray, i: IntArray, q_first_row: IntArray) -> CodeArray:
    """The last known (>= 0) code at or before fix row ``i`` within its voyage, else -1."""
    if not (codes >= 0).any():
        return np.full(i.size, -1, np.int16)
    rows = np.arange(codes.size)
    last_known = np.maximum.accumulate(np.where(codes >= 0, rows, -1))
    src = last_known[i]
    return np.where(src >= q_first_row, codes[np.clip(src, 0, None)], -1).astype(np.int16)


def resample(
    fixes: Fixes, voyages: Voyages, step_s: int = MINUTE_S, offset_s: int = 0
) -> Resampled:
    """Grid points of every voyage: times ``offset_s + k * step_s`` (epoch s) within each voyage.

    With the default ``step_s=60, offset_s=0`` this is the paper's per-minute grid aligned to whole
    minutes. ``fixes`` must be sorted by (mmsi, t_s) and ``voyages`` must index into it.
    """
    n_voy = len(voyages)
    rows = concat_ranges(voyages.start, voyages.stop)
    voyage_of_row = np.repeat(np.arange(n_voy, dtype=np.int64), voyages.n_fixes)
    t0 = voyages.start_s
    span = int((voyages.end_s - t0).max()) + 2 * step_s + 1 if n_voy else 1
    t_local = fixes.t_s[rows] - t0[voyage_of_row]
    key = voyage_of_row * span + t_local

    q_first = -((offset_s - t0) // step_s) * step_s + offset_s  # first grid time >= t0
    q_last = (voyages.end_s - offset_s) // step_s * step_s + offset_s
    n_points = np.maximum((q_last - q_first) // step_s + 1, 0).astype(np.int64)
    q_voyage = np.repeat(np.arange(n_voy, dtype=np.int64), n_points)
    q_start = np.concatenate(([0], np.cumsum(n_points)[:-1])).astype(np.int64)
    within = np.arange(q_voyage.size, dtype=np.int64) - q_start[q_voyage]
    q_t = q_first[q_voyage] + within * step_s
    q_local = q_t - t0[q_voyage]
    qkey = q_voyage * span + q_local

    # Every grid time lies between fix rows i and j = min(i + 1, the voyage's last row): grid
    # times never precede a voyage's first fix nor follow its last.
    first_row = np.concatenate(([0], np.cumsum(voyages.n_fixes)[:-1])).astype(np.int64)
    last_row = first_row + voyages.n_fixes - 1
    i = np.searchsorted(key, qkey, side="right") - 1
    q_first_row = first_row[q_voyage]
    i = np.maximum(i, q_first_row)
    j = np.minimum(i + 1, last_row[q_voyage])
    t_i = t_local[i]
    dt = (t_local[j] - t_i).astype(np.float64)
    w = np.zeros(qkey.size)
    moving = dt > 0
    w[moving] = (q_local[moving] - t_i[moving]) / dt[moving]
    row_first = first_row[voyage_of_row]
    row_last = last_row[voyage_of_row]

    def lin(values: FloatArray, period: float | None) -> FloatArray:
        v = values[rows]
        if np.isnan(v).all():
            return np.full(qkey.size, np.nan)
        v = _fill_unknown(v, t_local, row_first, row_last, period)
        v0 = v[i]
        step = v[j] - v0
        if period is not None:
            half = period / 2.0
            step = (step + half) % period - half
        return np.asarray(v0 + w * step, np.float64)

    lat = lin(fixes.lat, None)
    lon = lin(fixes.lon, 360.0)
    lon = (lon + 180.0) % 360.0 - 180.0
    sog = lin(fixes.sog_kn, None)
    cog = lin(fixes.cog_deg, 360.0) % 360.0
    vtype = _forward_fill_codes(fixes.vessel_type[rows], i, q_first_row)
    status = _forward_fill_codes(fixes.nav_status[rows], i, q_first_row)
    return Resampled(
        voyage=q_voyage,
        t_s=q_t.astype(np.int64),
        lat=lat,
        lon=lon,
        sog_kn=sog,
        cog_deg=cog,
        vessel_type=vtype,
        nav_status=status,
        n_points=n_points,
    )
