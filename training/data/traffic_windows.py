"""The traffic map as extra raster channels of the gated actor (``vts train --traffic-map``).

Opt-in retraining option (issue 8 item 4): the CNN reads, beside the 10 displacement rasters, the
5 channels of :meth:`service.core.traffic_map.TrafficMap.patch` around the vessel (same grid and
span as the rasters, rotated into its motion frame), for every rolled step at that step's origin.

- :func:`map_points`: the points the map may be built from (the run's training part: the split
  column's ``train``, the files other than the held-out one, or the points before the time cut).
- :class:`WindowMapPatches`: the patch function of one set of windows. Training and validation
  windows read the out-of-fold map that never saw their voyage
  (:func:`training.data.traffic.out_of_fold_maps`), test windows the map of the whole training
  part (what is shipped). Map dropout: a fixed share of the training windows sees zeros, what a
  vessel outside the map's coverage sees, so zeros keep the region-invariant behaviour.
- :data:`MIRROR_NEGATE`: map channels whose sign flips in a mirror image (v_right, lane_sin2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.model_card import TrafficMapRef
from service.core.traffic_map import C_MAP, CHANNELS, TrafficMap
from training.data.traffic import RUN_FILE, OutOfFoldMaps, ship_traffic_map

#: ``(lat [B], lon [B], heading [B, 2]) -> [B, C_MAP, N, N]``: what the rollout concatenates.
PatchFn = Callable[[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike], npt.NDArray[np.float32]]
#: Share of training windows whose map channels are zeroed (T's study: 0.5).
MAP_DROPOUT: Final = 0.5
#: Map channels negated when a sample is mirrored across its forward axis.
MIRROR_NEGATE: Final = (CHANNELS.index("v_right"), CHANNELS.index("lane_sin2"))


def map_points(
    points: pl.DataFrame,
    *,
    split: str = "voyage",
    holdout_source: str | None = None,
    cut_s: float | None = None,
) -> pl.DataFrame:
    """``points`` whose ``split`` is ``train`` exactly where the run may build its map from."""
    if split == "time":
        assert cut_s is not None, "the time split needs its cut"
        train = pl.col("t_s") < cut_s
    elif holdout_source is not None:
        train = pl.col("source") != holdout_source
    else:
        train = pl.col("split") == "train"
    return points.with_columns(
        pl.when(train).then(pl.lit("train")).otherwise(pl.lit("test")).alias("split")
    )


@dataclass
class WindowMapPatches:
    """Map patches of a set of windows (row ``i`` = window ``i``)."""

    source: OutOfFoldMaps | TrafficMap
    """Out-of-fold maps (training, validation) or one map (test, zeroed-map checks)."""
    voyage_idx: npt.NDArray[np.int64]
    """Voyage of each window (picks its out-of-fold map)."""
    keep: npt.NDArray[np.bool_]
    """False: the window's map channels are zero (map dropout)."""
    grid_n: int
    span_km: float

    @classmethod
    def of(
        cls,
        source: OutOfFoldMaps | TrafficMap,
        voyage_idx: npt.ArrayLike,
        *,
        grid_n: int,
        span_km: float,
        dropout: float = 0.0,
        seed: int = 0,
    ) -> WindowMapPatches:
        """Patches of windows of ``voyage_idx``; ``dropout`` of them (random, fixed) see zeros."""
        v = np.asarray(voyage_idx, np.int64).ravel()
        keep = np.random.default_rng(seed).random(v.size) >= dropout
        return cls(source, v, keep, grid_n, span_km)

    def patch_rows(
        self,
        rows: npt.ArrayLike,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        heading: npt.ArrayLike,
    ) -> npt.NDArray[np.float32]:
        """``[B, C_MAP, N, N]`` for windows ``rows`` at positions ``lat, lon`` ``[B]``."""
        r = np.asarray(rows, np.int64).ravel()
        if isinstance(self.source, OutOfFoldMaps):
            out = self.source.patch(
                self.voyage_idx[r],
                lat_deg,
                lon_deg,
                heading,
                grid_n=self.grid_n,
                span_km=self.span_km,
            )
        else:
            out = self.source.patch(
                lat_deg, lon_deg, heading, grid_n=self.grid_n, span_km=self.span_km
            )
        out = np.asarray(out, np.float32)
        out[~self.keep[r]] = 0.0
        return out

    def rows(self, rows: npt.ArrayLike) -> PatchFn:
        """The patch function of the windows ``rows`` (in that order)."""
        r = np.asarray(rows, np.int64).ravel().copy()
        return lambda lat, lon, heading: self.patch_rows(r, lat, lon, heading)

    def __call__(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, heading: npt.ArrayLike
    ) -> npt.NDArray[np.float32]:
        """Patches of every window, in order (a rollout over the whole set)."""
        return self.patch_rows(np.arange(self.voyage_idx.size), lat_deg, lon_deg, heading)


def zero_patches(grid_n: int) -> PatchFn:
    """All-zero map channels: a vessel outside the map's coverage."""

    def patch(
        lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, heading: npt.ArrayLike
    ) -> npt.NDArray[np.float32]:
        n = np.asarray(lat_deg).size
        return np.zeros((n, C_MAP, grid_n, grid_n), np.float32)

    return patch


def with_patches(
    maps: npt.NDArray[np.float32],
    patches: PatchFn | None,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    heading: npt.ArrayLike,
) -> npt.NDArray[np.float32]:
    """``maps`` with the map channels appended (``maps`` unchanged when ``patches`` is None)."""
    if patches is None:
        return maps
    extra = np.asarray(patches(lat_deg, lon_deg, heading), np.float32)
    return np.ascontiguousarray(np.concatenate([maps, extra], axis=1), np.float32)


def ship_run_map(run: Path, info: dict[str, Any], onnx_path: Path) -> TrafficMapRef:
    """``vts export`` of a ``--traffic-map`` run: its full-train map beside ``onnx_path``."""
    tmap = TrafficMap.load(run / info.get("file", RUN_FILE))
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    return ship_traffic_map(
        tmap,
        onnx_path,
        grid_n=int(info["grid_n"]),
        span_km=float(info["span_km"]),
        channels=tuple(info.get("channels", CHANNELS)),
    )


@dataclass
class RunMaps:
    """The traffic-map inputs of one ``vts train --traffic-map`` run."""

    fit: WindowMapPatches
    """Out-of-fold maps, ``dropout`` of the windows zeroed."""
    val: WindowMapPatches
    """Out-of-fold maps, none zeroed (validation chooses with the map in place)."""
    test: WindowMapPatches
    """The full training part's map (what is shipped)."""
    test_zeroed: PatchFn
    """Zeros for the test windows: every vessel outside coverage."""
    info: dict[str, Any]
    """``train_log.json``'s ``traffic_map`` block (what ``vts export`` ships)."""


def build_run_maps(
    points: pl.DataFrame,
    voyage_idx: tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike],
    out: Path,
    *,
    grid_n: int,
    span_km: float,
    split: str = "voyage",
    holdout_source: str | None = None,
    cut_s: float | None = None,
    dropout: float = MAP_DROPOUT,
    n_folds: int = 5,
    seed: int = 0,
) -> RunMaps:
    """Out-of-fold maps for the fit and validation windows, the full map for test (saved as
    ``out / RUN_FILE``); ``voyage_idx`` = the (fit, val, test) windows' voyages."""
    from training.data.traffic import out_of_fold_maps

    frame = map_points(points, split=split, holdout_source=holdout_source, cut_s=cut_s)
    oof = out_of_fold_maps(frame, n_folds=n_folds, seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    oof.full.save(out / RUN_FILE)
    kw: dict[str, Any] = {"grid_n": grid_n, "span_km": span_km}
    fit_v, val_v, test_v = voyage_idx
    fit = WindowMapPatches.of(oof, fit_v, dropout=dropout, seed=seed, **kw)
    info = {
        "file": RUN_FILE,
        "channels": list(CHANNELS),
        "grid_n": grid_n,
        "span_km": span_km,
        "cells": oof.full.n_cells,
        "content_sha256": oof.full.content_sha256,
        "n_folds": n_folds,
        "dropout": dropout,
        "fit_windows_zeroed": float(np.mean(~fit.keep)) if fit.keep.size else 0.0,
        "leakage": "fit/validation windows read the map built without their voyage's fold; "
        "test windows the map of the whole training part",
    }
    return RunMaps(
        fit=fit,
        val=WindowMapPatches.of(oof, val_v, **kw),
        test=WindowMapPatches.of(oof.full, test_v, **kw),
        test_zeroed=zero_patches(grid_n),
        info=info,
    )
