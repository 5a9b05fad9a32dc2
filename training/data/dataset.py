"""The prepared dataset: per-minute voyage points, hourly windows, and the files that hold them.

On disk (``vts prepare --out DIR``):

* ``manifest.json``: counts (vessels, voyages, points, train/test voyages and samples), drops by
  reason, the configuration, the inputs and a content hash;
* ``points.parquet``: per-minute resampled points of the kept voyages, sorted by (voyage_idx, t_s):
  voyage_idx int32, voyage_id str, mmsi int64, source str (input file stem), t_s int64 (epoch s on
  whole minutes), lat, lon, sog_kn, cog_deg float64 (NaN where the source has none), split
  ("train"|"test"), plus the forward-filled codes vessel_type and nav_status int16 (-1 unknown);
* ``voyages.parquet``: voyage_idx, voyage_id, mmsi, source, split, start_s, end_s, n_points
  (start_s/end_s: first and last per-minute point), n_fixes (cleaned reports), first_fix_s and
  last_fix_s (the first and last cleaned report);
* ``windows_train.npz`` / ``windows_test.npz``: the arrays of :class:`Windows`.

A window is 15 hourly points of one voyage: 11 of history (10 displacements, column ``ORIGIN`` = 10
is the latest) and up to 4 of future (the 1 h target and the multi-step targets); hours after the
voyage's end are NaN. Windows never cross a voyage boundary, so never span a gap over 1 h.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H, STEP_S
from service.errors import DataFormatError

WINDOW_POINTS: Final = HISTORY_STEPS + 1 + MAX_HORIZON_H
"""Hourly points in one window (15)."""
ORIGIN: Final = HISTORY_STEPS
"""Column of the window's origin (the latest history point, 10)."""
MINUTE_S: Final = 60

MANIFEST: Final = "manifest.json"
POINTS: Final = "points.parquet"
VOYAGES: Final = "voyages.parquet"
WINDOWS_TRAIN: Final = "windows_train.npz"
WINDOWS_TEST: Final = "windows_test.npz"


@dataclass(frozen=True)
class Windows:
    """Hourly training/evaluation windows, one row per sample."""

    t_s: npt.NDArray[np.float64]
    """[S, 15] epoch s of the hourly points."""
    lat: npt.NDArray[np.float64]
    """[S, 15] deg; NaN where the voyage ended before that hour."""
    lon: npt.NDArray[np.float64]
    """[S, 15] deg; NaN where the voyage ended before that hour."""
    sog_kn: npt.NDArray[np.float64]
    """[S] SOG at the origin, knots; NaN if unknown."""
    cog_deg: npt.NDArray[np.float64]
    """[S] COG at the origin, degrees; NaN if unknown."""
    voyage_idx: npt.NDArray[np.int64]
    """[S] the voyage (``voyages.parquet`` row) the window comes from."""
    mmsi: npt.NDArray[np.int64]
    """[S]"""
    n_future: npt.NDArray[np.int64]
    """[S] valid future hours, 1..4."""

    def __len__(self) -> int:
        return int(self.voyage_idx.size)

    def subset(self, index: npt.NDArray[np.bool_] | npt.NDArray[np.int64]) -> Windows:
        """The windows selected by a boolean mask or an index array."""
        return Windows(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @classmethod
    def empty(cls) -> Windows:
        """No windows (arrays with zero rows and the right shapes)."""
        grid = np.zeros((0, WINDOW_POINTS))
        vec = np.zeros(0)
        ints = np.zeros(0, np.int64)
        return cls(grid, grid.copy(), grid.copy(), vec, vec.copy(), ints, ints.copy(), ints.copy())

    @classmethod
    def concat(cls, parts: list[Windows]) -> Windows:
        """All windows of several parts, in order."""
        if not parts:
            return cls.empty()
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    def save(self, path: Path) -> None:
        """Write as an uncompressed ``.npz`` with one array per field."""
        np.savez(path, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> Windows:
        """Read a file written by :meth:`save`."""
        with np.load(path) as data:
            missing = [f.name for f in fields(cls) if f.name not in data]
            if missing:
                raise DataFormatError(f"{path}: windows file lacks arrays {missing}")
            return cls(**{f.name: np.asarray(data[f.name]) for f in fields(cls)})


def make_windows(points: pl.DataFrame, *, offset_min: int = 0) -> Windows:
    """Every window of the per-minute points of any voyages.

    Each voyage's hourly grid starts ``offset_min`` minutes after its first point, with a stride of
    1 h; a window starts at every grid hour that has 11 history points and at least one future
    point. ``points`` needs the columns voyage_idx, mmsi, t_s, lat, lon and optionally sog_kn and
    cog_deg; it need not be sorted. A grid hour missing from the points (a filtered frame) ends the
    voyage's usable grid there, so no window ever spans missing points.
    """
    assert offset_min >= 0, f"offset_min must be >= 0, got {offset_min}"
    if points.height == 0:
        return Windows.empty()
    cols: list[str] = ["voyage_idx", "mmsi", "t_s", "lat", "lon"]
    extra: list[str] = [c for c in ("sog_kn", "cog_deg") if c in points.columns]
    frame = points.select(cols + extra).sort(["voyage_idx", "t_s"])
    voy = frame.get_column("voyage_idx").cast(pl.Int64).to_numpy()
    t = frame.get_column("t_s").cast(pl.Int64).to_numpy()
    lat = frame.get_column("lat").to_numpy()
    lon = frame.get_column("lon").to_numpy()
    mmsi = frame.get_column("mmsi").cast(pl.Int64).to_numpy()
    n = t.size
    sog = frame.get_column("sog_kn").to_numpy() if "sog_kn" in extra else np.full(n, np.nan)
    cog = frame.get_column("cog_deg").to_numpy() if "cog_deg" in extra else np.full(n, np.nan)

    starts = np.flatnonzero(np.concatenate(([True], voy[1:] != voy[:-1])))
    stops = np.append(starts[1:], n)
    t_first = t[starts]
    t_last = t[stops - 1]
    grid0 = t_first + offset_min * MINUTE_S
    n_hours = np.where(t_last >= grid0, (t_last - grid0) // STEP_S + 1, 0)

    # Locate every grid hour of every voyage among the points (exact minute match required).
    v_of_hour = np.repeat(np.arange(starts.size), n_hours)
    hour_start = np.concatenate(([0], np.cumsum(n_hours)[:-1]))
    k = np.arange(v_of_hour.size) - hour_start[v_of_hour]
    t_hour = grid0[v_of_hour] + k * STEP_S
    span = int((t_last - t_first).max()) + STEP_S * (WINDOW_POINTS + 1)
    key_pts = (np.repeat(np.arange(starts.size), stops - starts) * span) + (
        t - t_first[np.repeat(np.arange(starts.size), stops - starts)]
    )
    key_hour = v_of_hour * span + (t_hour - t_first[v_of_hour])
    pos = np.searchsorted(key_pts, key_hour)
    pos_c = np.minimum(pos, n - 1)
    found = (pos < n) & (key_pts[pos_c] == key_hour)
    # A missing hour truncates the voyage's grid there (hours before it stay usable).
    missing_before = (
        np.cumsum(~found) - np.concatenate(([0], np.cumsum(~found)))[hour_start][v_of_hour]
    )
    usable = found & (missing_before == 0)
    n_usable = np.bincount(v_of_hour[usable], minlength=starts.size)

    n_win = np.maximum(n_usable - ORIGIN - 1, 0)
    w_voy = np.repeat(np.arange(starts.size), n_win)
    w_first_hour = hour_start[w_voy] + (
        np.arange(w_voy.size) - np.concatenate(([0], np.cumsum(n_win)[:-1]))[w_voy]
    )
    cols_idx = w_first_hour[:, None] + np.arange(WINDOW_POINTS)[None, :]
    k_in_voy = cols_idx - hour_start[w_voy][:, None]
    valid = k_in_voy < n_usable[w_voy][:, None]
    cols_c = np.minimum(cols_idx, max(v_of_hour.size - 1, 0))
    rows = pos_c[cols_c]
    t_grid = (grid0[w_voy][:, None] + k_in_voy * STEP_S).astype(np.float64)
    lat_w = np.where(valid, lat[rows], np.nan)
    lon_w = np.where(valid, lon[rows], np.nan)
    origin_rows = rows[:, ORIGIN]
    n_future = valid[:, ORIGIN + 1 :].sum(axis=1).astype(np.int64)
    return Windows(
        t_s=t_grid,
        lat=lat_w,
        lon=lon_w,
        sog_kn=sog[origin_rows].astype(np.float64),
        cog_deg=cog[origin_rows].astype(np.float64),
        voyage_idx=voy[starts][w_voy].astype(np.int64),
        mmsi=mmsi[origin_rows].astype(np.int64),
        n_future=n_future,
    )


@dataclass(frozen=True)
class Dataset:
    """A prepared dataset directory, loaded."""

    root: Path
    manifest: dict[str, Any]
    points: pl.DataFrame
    voyages: pl.DataFrame
    train: Windows
    test: Windows


def load_dataset(root: Path) -> Dataset:
    """Load a directory written by ``vts prepare``; DataFormatError when files are missing."""
    root = Path(root)
    missing = [
        name
        for name in (MANIFEST, POINTS, VOYAGES, WINDOWS_TRAIN, WINDOWS_TEST)
        if not (root / name).is_file()
    ]
    if missing:
        raise DataFormatError(f"{root}: not a prepared dataset (missing {', '.join(missing)})")
    manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    return Dataset(
        root=root,
        manifest=manifest,
        points=pl.read_parquet(root / POINTS),
        voyages=pl.read_parquet(root / VOYAGES),
        train=Windows.load(root / WINDOWS_TRAIN),
        test=Windows.load(root / WINDOWS_TEST),
    )


def window_fine_tracks(
    points: pl.DataFrame, windows: Windows
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``[S, FINE_POINTS]`` lat, lon of each window's fine track (5-minute grid, 10 h, ending at
    the window's origin), read from the per-minute ``points`` of its voyage.

    The grid times are whole minutes (the origin is one), so every point is a per-minute point;
    the service builds the same grid from its stored fixes (:func:`service.core.state.fine_track`).
    """
    from service.core.state import FINE_POINTS, FINE_STEP_S

    frame = points.select(["voyage_idx", "t_s", "lat", "lon"]).sort(["voyage_idx", "t_s"])
    voy = frame.get_column("voyage_idx").cast(pl.Int64).to_numpy()
    t = frame.get_column("t_s").cast(pl.Int64).to_numpy()
    lat = frame.get_column("lat").to_numpy()
    lon = frame.get_column("lon").to_numpy()
    stride = np.int64(2**33)
    keys = voy * stride + t
    origin = windows.t_s[:, ORIGIN].astype(np.int64)
    offsets = FINE_STEP_S * np.arange(FINE_POINTS - 1, -1, -1, dtype=np.int64)
    query = windows.voyage_idx.astype(np.int64)[:, None] * stride + origin[:, None] - offsets
    pos = np.searchsorted(keys, query.ravel())
    pos_c = np.minimum(pos, keys.size - 1)
    found = keys[pos_c] == query.ravel()
    if not bool(found.all()):
        raise DataFormatError(
            f"{int((~found).sum())} fine-track points are missing from the per-minute points"
        )
    shape = query.shape
    return lat[pos_c].reshape(shape), lon[pos_c].reshape(shape)


def time_split_windows(
    windows: Windows, fraction: float = 0.2
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_], float]:
    """Masks ``(train, test)`` of a time split and the cut (epoch s): test windows have their
    origin in the last ``fraction`` of the windows' time span; train windows end (last future
    hour included) before the cut, so no training truth lies in the test period."""
    assert 0.0 < fraction < 1.0, f"fraction must be in (0, 1), got {fraction}"
    first = float(np.nanmin(windows.t_s[:, 0]))
    last = float(np.nanmax(windows.t_s[:, ORIGIN]))
    cut = last - fraction * (last - first)
    test = windows.t_s[:, ORIGIN] >= cut
    end = windows.t_s[:, ORIGIN] + STEP_S * windows.n_future
    train = end < cut
    return train, test, cut


#: Split kinds of a run (``vts train --split``): the dataset's voyage split, or a time split.
SPLIT_KINDS: Final = ("voyage", "time")

#: The most fit windows ``vts train``'s full preset trains on (drawn at random over the fit
#: voyages) and ``vts evaluate`` fits the baselines on, so both see as many. A 4-month,
#: 800-vessel season gives ~330,000 at the 15-minute stride; the bundled set's 5,313 stay under
#: it. More data still pays at the bundled set's size (test RMSE -7 / -6 / -5 / -4 % at 1-4 h
#: from 74 to 147 fit voyages, reports/learning-curve-voyages.md; -9 % at 1 h from 1,061 to
#: 4,198 fit windows per member, reports/learning-curve.md), so the cap is what the 20-minute
#: budget allows: 40,000 took 337 s (peak 5.8 GiB) for the 3-member ensemble fine-tuned on the
#: season of reports/bench-retrain-scale.md on 2 idle cores, and the warm start's time is linear
#: in the windows (fixed rounds x epochs). It was 6,000 (baselines 20,000) until 2026-12-25.
MAX_FIT_WINDOWS: Final = 40_000


def random_subset(n: int, cap: int | None, seed: int = 0) -> npt.NDArray[np.int64] | None:
    """Sorted indices of ``cap`` of ``n`` items drawn at random without replacement (``seed``),
    or None when nothing is to be dropped (``cap`` None or at least ``n``)."""
    if cap is None or n <= cap:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, cap, replace=False))


def windows_at_offsets(points: pl.DataFrame, offsets_min: list[int] | tuple[int, ...]) -> Windows:
    """Windows of ``points`` on hourly grids starting ``offsets_min`` minutes after each voyage
    (the training stride's augmentation), in the order of the offsets."""
    return Windows.concat([make_windows(points, offset_min=int(o)) for o in offsets_min])


def split_windows(
    ds: Dataset,
    offsets_min: list[int] | tuple[int, ...],
    split: str = "voyage",
    holdout_source: str | None = None,
) -> tuple[Windows, Windows, dict[str, Any]]:
    """``(train, test, description)``: the one definition of a run's split, shared by ``vts
    train`` and ``vts evaluate`` so the baselines are fitted and everything is scored on the
    same sides of it.

    ``split="voyage"``: the dataset's split column (or ``holdout_source``'s file as the test
    set), train windows at every start offset. ``split="time"``: every voyage's windows; test =
    origins in the last 20 % of the time span (1 h stride, as judged), train = windows that end
    before the cut (:func:`time_split_windows`); the description carries ``cut_s``.
    """
    if split not in SPLIT_KINDS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLIT_KINDS}")
    info: dict[str, Any] = {"kind": split}
    if split == "time":
        if holdout_source is not None:
            raise ValueError("a time split and a held-out source exclude each other")
        every = windows_at_offsets(ds.points, offsets_min)
        hourly = make_windows(ds.points)
        train_mask, _, cut = time_split_windows(every)
        test_mask = hourly.t_s[:, ORIGIN] >= cut  # the same cut, judged on the 1 h stride
        info["cut_s"] = cut
        return every.subset(train_mask), hourly.subset(test_mask), info
    if holdout_source is not None:
        sources = set(ds.points.get_column("source").unique().to_list())
        if holdout_source not in sources:
            raise ValueError(f"unknown source {holdout_source!r}; the dataset has {sources}")
        info["holdout_source"] = holdout_source
        train = windows_at_offsets(
            ds.points.filter(pl.col("source") != holdout_source), offsets_min
        )
        return train, make_windows(ds.points.filter(pl.col("source") == holdout_source)), info
    return (
        windows_at_offsets(ds.points.filter(pl.col("split") == "train"), offsets_min),
        ds.test,
        info,
    )
