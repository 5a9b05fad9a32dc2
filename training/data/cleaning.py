"""Cleaning raw AIS reports (the paper's rules plus the ITU-R M.1371 sentinels), counted by reason.

Every report that is dropped is counted under exactly one reason, the first in
:data:`DROP_REASONS` that applies, in this order:

1. ``time_missing``: the timestamp could not be parsed;
2. ``position_missing``: latitude or longitude empty;
3. ``position_not_available``: lat 91 deg or lon 181 deg (the standard's "not available");
4. ``position_out_of_range``: |lat| > 90 deg or |lon| > 180 deg;
5. ``mmsi_invalid``: not nine digits (100000000..999999999);
6. ``vessel_type``: the vessel's type is not in the configured set (only when the source has types);
7. ``outside_bbox``: outside the optional bounding box;
8. ``duplicate_timestamp``: a second report of one vessel at the same second (the first is kept);
9. ``sog_over_max``: reported SOG above 30 kn (the paper);
10. ``course_flip``: COG more than 90 deg away from that of the previous kept fix with a COG,
    within 10 s (the paper);
11. ``implied_speed``: the move from the previous kept fix implies more than 30 kn (GPS jumps).

The last two are sequential ("previous *kept* fix"): a jump is compared with the last good fix, not
with the jump before it. They run vectorised over consecutive pairs and fall back to a scalar loop
only from each violation until the track recovers, so the cost is that of numpy plus
O(violations + drops) Python steps. After a pause longer than ``reset_after_gap_s`` (1 h: where a
voyage would split anyway) the next fix starts afresh and is not compared with the one before.

Field values the standard marks as "not available" (SOG 102.3 kn, COG 360 deg, heading 511) and
values out of their range become NaN without dropping the report; they are counted in
:attr:`CleanResult.nulled`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.ais import (
    COG_NOT_AVAILABLE_DEG,
    COURSE_FLIP_WINDOW_S,
    HEADING_NOT_AVAILABLE_DEG,
    LAT_NOT_AVAILABLE_DEG,
    LON_NOT_AVAILABLE_DEG,
    MAX_COURSE_CHANGE_DEG,
    MAX_SOG_KN,
    METERS_PER_NM,
    MMSI_MAX,
    MMSI_MIN,
    SOG_NOT_AVAILABLE_KN,
    VOYAGE_GAP_S,
)
from service.core.geodesy import EARTH_RADIUS_KM

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

DROP_REASONS: Final = (
    "time_missing",
    "position_missing",
    "position_not_available",
    "position_out_of_range",
    "mmsi_invalid",
    "vessel_type",
    "outside_bbox",
    "duplicate_timestamp",
    "sog_over_max",
    "course_flip",
    "implied_speed",
)
NULLED_FIELDS: Final = (
    "sog_not_available",
    "sog_out_of_range",
    "cog_not_available",
    "cog_out_of_range",
    "heading_not_available",
    "heading_out_of_range",
)


@dataclass(frozen=True)
class BBox:
    """A longitude/latitude box in degrees; ``lon_min > lon_max`` means it crosses 180 deg."""

    lon_min: float
    lat_min: float
    lon_max: float
    lat_max: float

    def __post_init__(self) -> None:
        assert -90.0 <= self.lat_min <= self.lat_max <= 90.0, (
            f"bbox latitudes must satisfy -90 <= lat_min <= lat_max <= 90, got {self}"
        )
        assert -180.0 <= self.lon_min <= 180.0 and -180.0 <= self.lon_max <= 180.0, (
            f"bbox longitudes must be within [-180, 180], got {self}"
        )

    def contains(self, lat_deg: FloatArray, lon_deg: FloatArray) -> BoolArray:
        """Which points lie inside (edges included)."""
        in_lat = (lat_deg >= self.lat_min) & (lat_deg <= self.lat_max)
        if self.lon_min <= self.lon_max:
            in_lon = (lon_deg >= self.lon_min) & (lon_deg <= self.lon_max)
        else:
            in_lon = (lon_deg >= self.lon_min) | (lon_deg <= self.lon_max)
        return np.asarray(in_lat & in_lon, np.bool_)


@dataclass(frozen=True)
class CleaningConfig:
    """Thresholds of the cleaning stage; the defaults are the paper's and ITU-R M.1371's."""

    max_sog_kn: float = MAX_SOG_KN
    """Reports with a larger SOG are dropped (the paper: 30 kn)."""
    max_implied_speed_kn: float = MAX_SOG_KN
    """A fix whose move from the previous kept fix implies more is dropped."""
    max_course_change_deg: float = MAX_COURSE_CHANGE_DEG
    """A COG change larger than this ..."""
    course_flip_window_s: float = COURSE_FLIP_WINDOW_S
    """... within this many seconds of the previous kept fix is a fix error (the paper: 10 s)."""
    reset_after_gap_s: float = VOYAGE_GAP_S
    """After a pause longer than this the implied-speed check starts afresh."""
    vessel_types: tuple[int, ...] | None = tuple(range(70, 80))
    """Ship-and-cargo types kept when the source has types (the paper: cargo, 70-79); None: all."""
    bbox: BBox | None = None
    """Keep only reports inside this box; None: everywhere."""

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form for the dataset manifest."""
        return {
            "max_sog_kn": self.max_sog_kn,
            "max_implied_speed_kn": self.max_implied_speed_kn,
            "max_course_change_deg": self.max_course_change_deg,
            "course_flip_window_s": self.course_flip_window_s,
            "reset_after_gap_s": self.reset_after_gap_s,
            "vessel_types": None if self.vessel_types is None else list(self.vessel_types),
            "bbox": None if self.bbox is None else list(self.bbox.__dict__.values()),
        }


@dataclass
class Fixes:
    """Reports of one or more vessels as numpy columns (NaN for a missing float, -1 for a code)."""

    mmsi: IntArray
    t_s: IntArray
    lat: FloatArray
    lon: FloatArray
    sog_kn: FloatArray
    cog_deg: FloatArray
    heading_deg: FloatArray
    vessel_type: npt.NDArray[np.int16]
    nav_status: npt.NDArray[np.int16]

    def __len__(self) -> int:
        return int(self.t_s.size)

    def take(self, index: BoolArray | IntArray) -> Fixes:
        """The rows selected by a boolean mask or an index array, in that order."""
        return Fixes(**{name: value[index] for name, value in self.__dict__.items()})

    @classmethod
    def from_frame(cls, frame: pl.DataFrame) -> Fixes:
        """From the raw-report layout of :mod:`training.data.readers` (absent columns become
        unknown)."""
        n = frame.height

        def floats(name: str) -> FloatArray:
            if name not in frame.columns:
                return np.full(n, np.nan)
            return frame.get_column(name).cast(pl.Float64).fill_null(np.nan).to_numpy()

        def codes(name: str) -> npt.NDArray[np.int16]:
            if name not in frame.columns:
                return np.full(n, -1, np.int16)
            return frame.get_column(name).cast(pl.Int16).fill_null(-1).to_numpy().astype(np.int16)

        def ints(name: str, missing: int) -> IntArray:
            return frame.get_column(name).cast(pl.Int64).fill_null(missing).to_numpy()

        return cls(
            mmsi=ints("mmsi", -1),
            t_s=ints("t_s", np.iinfo(np.int64).min),
            lat=floats("lat"),
            lon=floats("lon"),
            sog_kn=floats("sog_kn"),
            cog_deg=floats("cog_deg"),
            heading_deg=floats("heading_deg"),
            vessel_type=codes("vessel_type"),
            nav_status=codes("nav_status"),
        )


@dataclass
class CleanResult:
    """Kept fixes sorted by (mmsi, t_s), and what was dropped or blanked, by reason."""

    fixes: Fixes
    drops: Counter[str] = field(default_factory=Counter)
    nulled: Counter[str] = field(default_factory=Counter)
    rows_in: int = 0
    rows: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Input row of each kept fix (``fixes`` row k is input row ``rows[k]``)."""


def sequential_filter(
    group_start: BoolArray,
    pair_bad: BoolArray,
    violates: Callable[[int, int], bool],
    restart: Callable[[int, int], bool],
) -> BoolArray:
    """Keep mask of a chain rule "row j is dropped if ``violates(last kept row, j)``".

    ``group_start[j]`` marks the first row of each vessel (always kept). ``pair_bad[j]`` must equal
    ``violates(j - 1, j)`` for rows that are not group starts, computed vectorised; it is exact
    wherever row ``j - 1`` is kept, which covers every row up to the first drop of a run. From each
    such violation the loop compares later rows with the last kept one until one passes (or
    ``restart(anchor, j)`` says the chain starts afresh), then resumes with the vectorised pairs.
    """
    n = pair_bad.size
    keep = np.ones(n, np.bool_)
    candidates = np.flatnonzero(pair_bad & ~group_start)
    resume = 0
    for k in candidates.tolist():
        if k < resume:
            continue
        anchor = k - 1
        j = k
        while j < n and not group_start[j]:
            if restart(anchor, j) or not violates(anchor, j):
                break
            keep[j] = False
            j += 1
        resume = j + 1
    return keep


def _implied_speed_rule(
    t_s: IntArray, lat_deg: FloatArray, lon_deg: FloatArray, max_kn: float, reset_s: float
) -> tuple[BoolArray, Callable[[int, int], bool], Callable[[int, int], bool]]:
    """Pair test "the move implies more than ``max_kn``", vectorised and scalar.

    The vectorised haversine compares ``a = hav(d / R)`` with ``sin^2(v dt / 2R)`` through the
    cheaper lower bound ``x^2 (1 - x^2 / 3)`` and confirms the few candidates exactly.
    """
    t = t_s.astype(np.float64)
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    dlat = np.diff(lat)
    dlon = np.diff(lon)
    wrap = np.abs(dlon) > np.pi
    if wrap.any():
        dlon[wrap] = (dlon[wrap] + np.pi) % (2.0 * np.pi) - np.pi
    cos_lat = np.cos(lat)
    a = np.sin(dlat * 0.5) ** 2 + cos_lat[:-1] * cos_lat[1:] * np.sin(dlon * 0.5) ** 2
    dt_s = np.diff(t)
    km_per_s = max_kn * METERS_PER_NM / 1000.0 / 3600.0
    x = dt_s * (km_per_s / (2.0 * EARTH_RADIUS_KM))
    x2 = x * x
    maybe = (a > x2 * (1.0 - x2 / 3.0)) & (dt_s <= reset_s)
    bad = np.zeros(t.size, np.bool_)
    cand = np.flatnonzero(maybe)

    def violates(i: int, j: int) -> bool:
        la, lb = float(lat[i]), float(lat[j])
        h = (
            math.sin((lb - la) / 2) ** 2
            + math.cos(la) * math.cos(lb) * math.sin((float(lon[j]) - float(lon[i])) / 2) ** 2
        )
        d_km = 2.0 * EARTH_RADIUS_KM * math.asin(math.sqrt(min(1.0, max(0.0, h))))
        return bool(d_km > km_per_s * (float(t[j]) - float(t[i])))

    def restart(i: int, j: int) -> bool:
        return bool(float(t[j]) - float(t[i]) > reset_s)

    if cand.size:
        h = np.clip(a[cand], 0.0, 1.0)
        d_km = 2.0 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(h))
        bad[cand + 1] = d_km > km_per_s * dt_s[cand]
    return bad, violates, restart


def _course_change_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    diff = np.abs((b - a + 180.0) % 360.0 - 180.0)
    return np.asarray(np.where(np.isnan(diff), 0.0, diff), np.float64)


def _course_flip_rule(
    t_s: IntArray, cog_deg: FloatArray, max_change_deg: float, window_s: float
) -> tuple[BoolArray, Callable[[int, int], bool], Callable[[int, int], bool]]:
    """Pair test "COG turned more than ``max_change_deg`` within ``window_s``"."""
    bad = np.zeros(t_s.size, np.bool_)
    close = np.flatnonzero(np.diff(t_s) <= window_s)
    if close.size:
        change = _course_change_deg(cog_deg[close], cog_deg[close + 1])
        bad[close[change > max_change_deg] + 1] = True

    def violates(i: int, j: int) -> bool:
        if int(t_s[j]) - int(t_s[i]) > window_s:
            return False
        change = abs((float(cog_deg[j]) - float(cog_deg[i]) + 180.0) % 360.0 - 180.0)
        return bool(change > max_change_deg)

    def restart(i: int, j: int) -> bool:
        return bool(int(t_s[j]) - int(t_s[i]) > window_s)

    return bad, violates, restart


def _group_start(mmsi: IntArray) -> BoolArray:
    start = np.ones(mmsi.size, np.bool_)
    start[1:] = mmsi[1:] != mmsi[:-1]
    return start


def _vessel_type_keep(
    mmsi: IntArray, vessel_type: npt.NDArray[np.int16], types: tuple[int, ...]
) -> BoolArray:
    """Rows of vessels whose most frequent reported type is in ``types``."""
    frame = pl.DataFrame({"mmsi": mmsi, "vessel_type": vessel_type})
    typed = frame.filter(pl.col("vessel_type") >= 0)
    mode = (
        typed.group_by("mmsi", "vessel_type")
        .len()
        .sort(["mmsi", "len", "vessel_type"], descending=[False, True, False])
        .unique("mmsi", keep="first")
    )
    kept = mode.filter(pl.col("vessel_type").is_in(list(types))).get_column("mmsi").to_numpy()
    return np.isin(mmsi, kept)


def _null_invalid(
    values: FloatArray, sentinel: float, upper: float, name: str, nulled: Counter[str]
) -> None:
    """Set the standard's "not available" value and values outside [0, upper] to NaN, in place."""
    na = np.abs(values - sentinel) < 1e-6
    with np.errstate(invalid="ignore"):
        bad = ~na & ((values < 0.0) | (values > upper))
    nulled[f"{name}_not_available"] += int(na.sum())
    nulled[f"{name}_out_of_range"] += int(bad.sum())
    values[na | bad] = np.nan


def _columns(frame: pl.DataFrame) -> dict[str, npt.NDArray[Any] | None]:
    """numpy columns of a raw-report frame; ``None`` for a column the source does not have."""
    out: dict[str, npt.NDArray[Any] | None] = {}
    for name in ("lat", "lon", "sog_kn", "cog_deg", "heading_deg"):
        if name in frame.columns:
            series = frame.get_column(name).cast(pl.Float64)
            if series.null_count():
                series = series.fill_null(np.nan)
            out[name] = series.to_numpy()
        else:
            out[name] = None
    for name in ("vessel_type", "nav_status"):
        out[name] = (
            frame.get_column(name).cast(pl.Int16).fill_null(-1).to_numpy().astype(np.int16)
            if name in frame.columns
            else None
        )
    out["mmsi"] = frame.get_column("mmsi").cast(pl.Int64).fill_null(-1).to_numpy()
    out["t_s"] = frame.get_column("t_s").cast(pl.Int64).fill_null(_NO_TIME).to_numpy()
    return out


_NO_TIME: Final = int(np.iinfo(np.int64).min)


def clean(
    frame: pl.DataFrame | Fixes,
    config: CleaningConfig | None = None,
    *,
    has_vessel_types: bool | None = None,
) -> CleanResult:
    """Drop every report the rules in this module reject; the rest sorted by (mmsi, t_s).

    ``has_vessel_types`` says whether the source carries ship types (default: whether ``frame``
    has a ``vessel_type`` column, or for :class:`Fixes` any known type); without types the
    vessel-type filter does not apply. Field values are blanked (see :attr:`CleanResult.nulled`)
    on the reports that pass the position, vessel and box checks.

    The work is done on an index of surviving rows; each column is gathered once at the end.
    """
    config = config or CleaningConfig()
    if isinstance(frame, pl.DataFrame):
        cols = _columns(frame)
        if has_vessel_types is None:
            has_vessel_types = cols["vessel_type"] is not None
    else:
        cols = {name: value for name, value in frame.__dict__.items()}
        if has_vessel_types is None:
            has_vessel_types = bool((frame.vessel_type >= 0).any())
    mmsi = cols["mmsi"]
    t = cols["t_s"]
    lat, lon = cols["lat"], cols["lon"]
    assert mmsi is not None and t is not None and lat is not None and lon is not None
    rows_in = int(t.size)
    drops: Counter[str] = Counter({reason: 0 for reason in DROP_REASONS})
    nulled: Counter[str] = Counter({name: 0 for name in NULLED_FIELDS})
    alive = np.ones(rows_in, np.bool_)

    def drop(reason: str, bad: BoolArray) -> None:
        hit = alive & bad
        drops[reason] += int(hit.sum())
        alive[hit] = False

    drop("time_missing", t == _NO_TIME)
    with np.errstate(invalid="ignore"):
        drop("position_missing", np.isnan(lat) | np.isnan(lon))
        drop(
            "position_not_available",
            (np.abs(lat - LAT_NOT_AVAILABLE_DEG) < 1e-9)
            | (np.abs(lon - LON_NOT_AVAILABLE_DEG) < 1e-9),
        )
        drop("position_out_of_range", (np.abs(lat) > 90.0) | (np.abs(lon) > 180.0))
    drop("mmsi_invalid", (mmsi < MMSI_MIN) | (mmsi > MMSI_MAX))
    idx = np.flatnonzero(alive)

    def keep_where(reason: str, keep: BoolArray) -> None:
        nonlocal idx
        drops[reason] += int(keep.size - keep.sum())
        idx = idx[keep]

    vessel_type = cols["vessel_type"]
    if has_vessel_types and config.vessel_types is not None and vessel_type is not None:
        keep_where(
            "vessel_type", _vessel_type_keep(mmsi[idx], vessel_type[idx], config.vessel_types)
        )
    if config.bbox is not None:
        keep_where("outside_bbox", config.bbox.contains(lat[idx], lon[idx]))

    # Sort by vessel, then time (stable: the first of duplicate timestamps stays first).
    m, tt = mmsi[idx], t[idx]
    t_min = int(tt.min()) if tt.size else 0
    if tt.size and int(tt.max()) - t_min < (1 << 33):
        key = (m << 33) | (tt - t_min)
        if not bool(np.all(key[1:] >= key[:-1])):
            # An unstable sort is 3x faster; among equal keys the earliest row is chosen below,
            # which is what a stable sort would have put first.
            order = np.argsort(key, kind="quicksort")
            key = key[order]
            start = np.ones(key.size, np.bool_)
            start[1:] = key[1:] != key[:-1]
            starts = np.flatnonzero(start)
            if starts.size < key.size:
                order[start] = np.minimum.reduceat(order, starts)
            idx = idx[order]
        first = np.ones(idx.size, np.bool_)
        first[1:] = key[1:] != key[:-1]
    else:
        order = np.lexsort((tt, m))
        idx = idx[order]
        m, tt = m[order], tt[order]
        first = np.ones(idx.size, np.bool_)
        first[1:] = (m[1:] != m[:-1]) | (tt[1:] != tt[:-1])
    keep_where("duplicate_timestamp", first)

    # Blank the standard's "not available" field values (gathered copies, edited in place).
    fields_k: dict[str, FloatArray | None] = {}
    for name, sentinel, upper, label in (
        ("sog_kn", SOG_NOT_AVAILABLE_KN, SOG_NOT_AVAILABLE_KN, "sog"),
        ("cog_deg", COG_NOT_AVAILABLE_DEG, COG_NOT_AVAILABLE_DEG, "cog"),
        ("heading_deg", float(HEADING_NOT_AVAILABLE_DEG), 359.999999, "heading"),
    ):
        column = cols[name]
        if column is None:
            fields_k[name] = None
            continue
        values = column[idx]
        _null_invalid(values, sentinel, upper, label, nulled)
        fields_k[name] = values

    def keep_fields(reason: str, keep: BoolArray) -> None:
        keep_where(reason, keep)
        for name, values in fields_k.items():
            if values is not None:
                fields_k[name] = values[keep]

    sog = fields_k["sog_kn"]
    if sog is not None:
        with np.errstate(invalid="ignore"):
            keep_fields("sog_over_max", ~(sog > config.max_sog_kn))

    cog = fields_k["cog_deg"]
    if cog is not None:
        has_cog = np.flatnonzero(~np.isnan(cog))
        if has_cog.size > 1:
            # Reports without a COG can neither flip nor anchor a flip: the rule skips them.
            sub = idx[has_cog]
            bad, violates, restart = _course_flip_rule(
                t[sub], cog[has_cog], config.max_course_change_deg, config.course_flip_window_s
            )
            keep_sub = sequential_filter(_group_start(mmsi[sub]), bad, violates, restart)
            keep = np.ones(idx.size, np.bool_)
            keep[has_cog[~keep_sub]] = False
            keep_fields("course_flip", keep)

    if idx.size > 1:
        bad, violates, restart = _implied_speed_rule(
            t[idx], lat[idx], lon[idx], config.max_implied_speed_kn, config.reset_after_gap_s
        )
        keep = sequential_filter(_group_start(mmsi[idx]), bad, violates, restart)
        keep_fields("implied_speed", keep)

    n = idx.size

    def float_out(name: str) -> FloatArray:
        values = fields_k.get(name)
        if values is None:
            column = cols[name]
            return np.full(n, np.nan) if column is None else column[idx]
        return values

    def code_out(name: str) -> npt.NDArray[np.int16]:
        column = cols[name]
        return np.full(n, -1, np.int16) if column is None else column[idx]

    fixes = Fixes(
        mmsi=mmsi[idx],
        t_s=t[idx],
        lat=lat[idx],
        lon=lon[idx],
        sog_kn=float_out("sog_kn"),
        cog_deg=float_out("cog_deg"),
        heading_deg=float_out("heading_deg"),
        vessel_type=code_out("vessel_type"),
        nav_status=code_out("nav_status"),
    )
    return CleanResult(fixes=fixes, drops=drops, nulled=nulled, rows_in=rows_in, rows=idx)
