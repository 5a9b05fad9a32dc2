"""Resampling voyages onto a regular time grid, the values of the paper's 1 s -> 1 min -> 1 h chain.

The paper interpolates each voyage linearly to 1 s, then keeps the values at whole minutes, then
at whole hours. Sampling a piecewise-linear curve at a subset of its times gives the same values as
interpolating the original fixes there directly, so this module computes them directly and
vectorised, for all voyages at once, without one row per second:

* the minute grid of a voyage is every whole minute (epoch s divisible by 60) from its first fix
  to its last;
* lat/lon are interpolated linearly between the bracketing fixes, longitude along the short way
  across the antimeridian (the semantics of :func:`service.resample.interp_track`);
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

from training.cleaning import Fixes
from training.voyages import Voyages

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
CodeArray = npt.NDArray[np.int16]

#: Seconds between two points of the paper's middle grid.
MINUTE_S = 60


@dataclass(frozen=True)
class Resampled:
    """Grid points of several voyages, sorted by (voyage, t_s)."""

    voyage: IntArray
    """Position of the point's voyage in the :class:`~training.voyages.Voyages` resampled."""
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


def _ranges(start: IntArray, stop: IntArray) -> IntArray:
    """Concatenation of ``arange(start[i], stop[i])`` for all i, vectorised."""
    lengths = stop - start
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.repeat(start - np.concatenate(([0], np.cumsum(lengths)[:-1])), lengths)
    return np.asarray(np.arange(total, dtype=np.int64) + offsets, np.int64)


@dataclass(frozen=True)
class _Brackets:
    """For each query: the rows ``i <= j`` around it, the weight of ``j``, and whether any."""

    i: IntArray
    j: IntArray
    w: FloatArray
    has: npt.NDArray[np.bool_]


def _brackets(
    key: IntArray,
    t_local: IntArray,
    voyage_of_row: IntArray,
    n_voyages: int,
    qkey: IntArray,
    q_local: IntArray,
    q_voyage: IntArray,
) -> _Brackets:
    bounds = np.searchsorted(voyage_of_row, np.arange(n_voyages + 1))
    first = bounds[q_voyage]
    last = np.maximum(bounds[q_voyage + 1] - 1, first)
    has = bounds[q_voyage + 1] > first
    i = np.clip(np.searchsorted(key, qkey, side="right") - 1, first, last)
    j = np.minimum(i + 1, last)
    if not has.all():
        i, j = np.where(has, i, 0), np.where(has, j, 0)
    span = (t_local[j] - t_local[i]).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, (q_local - t_local[i]) / span, 0.0)
    np.clip(w, 0.0, 1.0, out=w)
    return _Brackets(i=i, j=j, w=w, has=has)


def _apply(b: _Brackets, values: FloatArray, angle_period: float | None) -> FloatArray:
    v0 = values[b.i]
    step = values[b.j] - v0
    if angle_period is not None:
        half = angle_period / 2.0
        step = (step + half) % angle_period - half
    out = v0 + b.w * step
    if not b.has.all():
        out[~b.has] = np.nan
    return out


def _interp_linear(
    key: IntArray,
    t_local: IntArray,
    values: FloatArray,
    voyage_of_row: IntArray,
    n_voyages: int,
    qkey: IntArray,
    q_local: IntArray,
    q_voyage: IntArray,
    *,
    angle_period: float | None,
    full: _Brackets,
) -> FloatArray:
    """Values at query keys, linear between the bracketing valid rows of the same voyage.

    ``full`` are the brackets over all rows, used as they are when every value is known.
    """
    valid = ~np.isnan(values)
    if valid.all():
        return _apply(full, values, angle_period)
    if not valid.any() or qkey.size == 0:
        return np.full(qkey.size, np.nan)
    sub = _brackets(
        key[valid], t_local[valid], voyage_of_row[valid], n_voyages, qkey, q_local, q_voyage
    )
    return _apply(sub, values[valid], angle_period)


def _forward_fill_codes(
    key: IntArray, codes: CodeArray, row_first: IntArray, qkey: IntArray, q_row_first: IntArray
) -> CodeArray:
    """The last known (>= 0) code at or before each query key within its voyage, else -1."""
    if not (codes >= 0).any():
        return np.full(qkey.size, -1, np.int16)
    rows = np.arange(codes.size)
    last_known = np.maximum.accumulate(np.where(codes >= 0, rows, -1))
    i = np.searchsorted(key, qkey, side="right") - 1
    src = last_known[np.clip(i, 0, None)]
    ok = (i >= 0) & (src >= q_row_first)
    return np.where(ok, codes[np.clip(src, 0, None)], -1).astype(np.int16)


def resample(
    fixes: Fixes, voyages: Voyages, step_s: int = MINUTE_S, offset_s: int = 0
) -> Resampled:
    """Grid points of every voyage: times ``offset_s + k * step_s`` (epoch s) within each voyage.

    With the default ``step_s=60, offset_s=0`` this is the paper's per-minute grid aligned to whole
    minutes. ``fixes`` must be sorted by (mmsi, t_s) and ``voyages`` must index into it.
    """
    n_voy = len(voyages)
    rows = _ranges(voyages.start, voyages.stop)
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

    full = _brackets(key, t_local, voyage_of_row, n_voy, qkey, q_local, q_voyage)

    def lin(values: FloatArray, period: float | None) -> FloatArray:
        return _interp_linear(
            key,
            t_local,
            values[rows],
            voyage_of_row,
            n_voy,
            qkey,
            q_local,
            q_voyage,
            angle_period=period,
            full=full,
        )

    lat = lin(fixes.lat, None)
    lon = lin(fixes.lon, 360.0)
    lon = (lon + 180.0) % 360.0 - 180.0
    sog = lin(fixes.sog_kn, None)
    cog = lin(fixes.cog_deg, 360.0) % 360.0
    first_row_local = np.concatenate(([0], np.cumsum(voyages.n_fixes)[:-1])).astype(np.int64)
    row_first = first_row_local[q_voyage]
    vtype = _forward_fill_codes(key, fixes.vessel_type[rows], first_row_local, qkey, row_first)
    status = _forward_fill_codes(key, fixes.nav_status[rows], first_row_local, qkey, row_first)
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
