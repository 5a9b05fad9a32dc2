"""The regional traffic map of a prepared dataset, for training, export and the service.

``build_traffic_map(dataset.points)`` builds a :class:`service.core.traffic_map.TrafficMap` from
the per-minute points of the training split (density = vessel-minutes; velocity = the reported
SOG/COG where present and plausible, else the central difference of the positions 5 minutes either
side within the voyage).

Leakage: a map built from every training voyage holds each training window's own future track, so
a model fitted with it learns to follow its own trace, which no new vessel leaves.
:func:`out_of_fold_maps` builds one map per fold of voyages, each without that fold, and gives
every training (and validation) window the patch of the map that never saw its voyage; test windows
and the shipped model use the map of the whole training split (:attr:`OutOfFoldMaps.full`).

:func:`ship_traffic_map` writes the map beside an exported ONNX file and returns the sidecar
entry (:class:`service.core.model_card.TrafficMapRef`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.ais import MAX_SOG_KN, MAX_STEP_KM
from service.core.geodesy import knots_to_km_per_h, to_local_km
from service.core.model_card import TrafficMapRef, sha256_file
from service.core.traffic_map import C_MAP, CHANNELS, TrafficMap, TrafficMapConfig

#: The map's file name in a ``vts train`` run folder.
RUN_FILE: Final = "traffic_map.npz"
#: Minutes either side of a point for its velocity from positions.
HALF_WINDOW_MIN: Final = 5


def map_file_for(onnx_path: Path) -> Path:
    """``models/x.onnx`` -> ``models/x.traffic.npz``."""
    return onnx_path.with_suffix(".traffic.npz")


def point_velocities_kmh(
    points: pl.DataFrame, *, half_window_min: int = HALF_WINDOW_MIN
) -> pl.DataFrame:
    """``points`` sorted by (voyage_idx, t_s) with ``ve_kmh``, ``vn_kmh`` (east, north km/h).

    Reported SOG/COG where both are finite and plausible (SOG 0-30 kn, COG in [0, 360)); else the
    move from ``half_window_min`` minutes before to as many after (clipped to the voyage), over its
    time; NaN for a single-point voyage.
    """
    frame = points.sort(["voyage_idx", "t_s"])
    n = frame.height
    voy = frame.get_column("voyage_idx").to_numpy()
    t = frame.get_column("t_s").to_numpy().astype(np.float64)
    lat = frame.get_column("lat").to_numpy()
    lon = frame.get_column("lon").to_numpy()
    idx = np.arange(n)
    starts = np.flatnonzero(np.concatenate(([True], voy[1:] != voy[:-1]))) if n else idx
    stops = np.append(starts[1:], n)
    first = np.repeat(starts, stops - starts)
    last = np.repeat(stops - 1, stops - starts)
    j1 = np.maximum(idx - half_window_min, first)
    j2 = np.minimum(idx + half_window_min, last)
    east, north = to_local_km(lat[j1], lon[j1], lat[j2], lon[j2])
    dt_h = (t[j2] - t[j1]) / 3600.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ve = np.where(dt_h > 0, east / dt_h, np.nan)
        vn = np.where(dt_h > 0, north / dt_h, np.nan)
    if "sog_kn" in frame.columns and "cog_deg" in frame.columns:
        sog = frame.get_column("sog_kn").to_numpy().astype(np.float64)
        cog = frame.get_column("cog_deg").to_numpy().astype(np.float64)
        ok = np.isfinite(sog) & np.isfinite(cog) & (sog >= 0) & (sog <= MAX_SOG_KN)
        ok &= (cog >= 0) & (cog < 360.0)
        speed = knots_to_km_per_h(np.where(ok, sog, 0.0))
        rad = np.radians(np.where(ok, cog, 0.0))
        ve = np.where(ok, speed * np.sin(rad), ve)
        vn = np.where(ok, speed * np.cos(rad), vn)
    return frame.with_columns(pl.Series("ve_kmh", ve), pl.Series("vn_kmh", vn))


def build_traffic_map(
    points: pl.DataFrame,
    *,
    split: str | None = "train",
    exclude_voyages: npt.ArrayLike | None = None,
    config: TrafficMapConfig | None = None,
) -> TrafficMap:
    """The map of a dataset's points of ``split`` (None: all), less ``exclude_voyages``."""
    frame = points
    if split is not None:
        frame = frame.filter(pl.col("split") == split)
    if exclude_voyages is not None:
        drop = np.unique(np.asarray(exclude_voyages, np.int64))
        frame = frame.filter(~pl.col("voyage_idx").is_in(drop.tolist()))
    if frame.height == 0:
        raise ValueError(f"no points to build a traffic map from (split={split!r})")
    frame = point_velocities_kmh(frame)
    return TrafficMap.build(
        frame.get_column("lat").to_numpy(),
        frame.get_column("lon").to_numpy(),
        frame.get_column("ve_kmh").to_numpy(),
        frame.get_column("vn_kmh").to_numpy(),
        config=config,
    )


@dataclass(frozen=True)
class OutOfFoldMaps:
    """One map per fold of training voyages (built without it) and the map of all of them."""

    full: TrafficMap
    """Built from every training voyage: for test windows, export and the service."""
    maps: tuple[TrafficMap, ...]
    """``maps[k]`` is built without the voyages of fold ``k``."""
    fold_of_voyage: dict[int, int]
    """Fold of each training voyage (voyage_idx -> k)."""

    def fold_of(self, voyage_idx: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Fold of each voyage, -1 for voyages outside the training split (they see ``full``)."""
        v = np.asarray(voyage_idx, np.int64).ravel()
        return np.array([self.fold_of_voyage.get(int(x), -1) for x in v], np.int64)

    def patch(
        self,
        voyage_idx: npt.ArrayLike,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        heading: npt.ArrayLike,
        *,
        grid_n: int = 16,
        span_km: float = MAX_STEP_KM,
        channels: Sequence[str] = CHANNELS,
    ) -> npt.NDArray[np.float32]:
        """``[B, C, N, N]`` patches, each from the map that never saw its window's voyage."""
        lat = np.asarray(lat_deg, np.float64).ravel()
        lon = np.asarray(lon_deg, np.float64).ravel()
        h = np.asarray(heading, np.float64).reshape(-1, 2)
        fold = self.fold_of(voyage_idx)
        index = [CHANNELS.index(name) for name in channels]
        out = np.zeros((lat.size, len(index), grid_n, grid_n), np.float32)
        for k in np.unique(fold):
            rows = np.flatnonzero(fold == k)
            tmap = self.full if k < 0 else self.maps[int(k)]
            p = tmap.patch(lat[rows], lon[rows], h[rows], grid_n=grid_n, span_km=span_km)
            out[rows] = p[:, index] if len(index) != C_MAP else p
        return out


def out_of_fold_maps(
    points: pl.DataFrame,
    *,
    n_folds: int = 5,
    seed: int = 0,
    split: str = "train",
    config: TrafficMapConfig | None = None,
) -> OutOfFoldMaps:
    """Maps for leakage-free training: fold ``k``'s windows see the map built without fold ``k``.

    Folds are random groups of the split's voyages (``seed``), so each window's own voyage (before
    and after its origin) is never in the map it sees.
    """
    assert n_folds >= 2, f"n_folds must be at least 2, got {n_folds}"
    frame = points.filter(pl.col("split") == split)
    voyages = np.unique(frame.get_column("voyage_idx").to_numpy().astype(np.int64))
    assert voyages.size >= n_folds, f"{voyages.size} voyages cannot make {n_folds} folds"
    rng = np.random.default_rng(seed)
    folds = rng.permutation(np.arange(voyages.size) % n_folds)
    fold_of_voyage = {int(v): int(k) for v, k in zip(voyages, folds, strict=True)}
    full = build_traffic_map(frame, split=None, config=config)
    maps = tuple(
        build_traffic_map(frame, split=None, exclude_voyages=voyages[folds == k], config=config)
        for k in range(n_folds)
    )
    return OutOfFoldMaps(full=full, maps=maps, fold_of_voyage=fold_of_voyage)


def ship_traffic_map(
    tmap: TrafficMap,
    onnx_path: Path,
    *,
    grid_n: int,
    span_km: float,
    channels: Sequence[str] = CHANNELS,
) -> TrafficMapRef:
    """Write ``tmap`` beside ``onnx_path`` (``x.traffic.npz``); the sidecar's entry for it."""
    path = map_file_for(onnx_path)
    tmap.save(path)
    return TrafficMapRef(
        file=path.name,
        sha256=sha256_file(path),
        content_sha256=tmap.content_sha256,
        channels=list(channels),
        grid_n=grid_n,
        span_km=span_km,
        cells=tmap.n_cells,
    )
