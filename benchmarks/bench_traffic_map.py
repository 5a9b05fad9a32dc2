"""The regional traffic map on real tracks: coverage of held-out data, size, and cost per call.

Builds the traffic map (:mod:`service.core.traffic_map`) the way ``vts train`` does, from the
training part of each split of the bundled tracktable files, and measures

* coverage: the share of test windows whose origin (and whose 1-4 h future positions) lie in a
  1 km cell with training traffic, and the share of patch cells that are non-zero, for the New York
  week split in time (map from the first 80 % of the file's time span, test windows wholly in the
  last 20 %, the same cut as the evaluation's ``time-NYHarbor`` rotation) and for each
  leave-one-region-out rotation (map from the other two files: the generic case, where the
  channels should be empty);
* the map's size (file bytes, occupied cells) and build time;
* the cost of :meth:`TrafficMap.patch` per call at batch 1 and 1,000 (16 x 16 and 8 x 8 patches,
  span 55.56 km as the rasters) and of :meth:`TrafficMap.follow_lanes` (4 h, 6 substeps per hour),
  on this machine, median of repeats, with the load average (the machine is shared).

    python benchmarks/bench_traffic_map.py [--data var/dataset] [--out reports/traffic-map-bench]

Reads only the prepared dataset (``vts prepare --source tracktable --out var/dataset``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from service.core.ais import MAX_STEP_KM
from service.core.features import FeatureConfig, build_features
from service.core.traffic_map import TrafficMap
from training.data.dataset import ORIGIN, Windows, load_dataset, make_windows
from training.data.traffic import build_traffic_map

NY = "NYHarbor_2020_12_first_week"
TIME_FRACTION = 0.8
OFFSETS_MIN = (0, 15, 30, 45)


def windows_of(points: pl.DataFrame) -> Windows:
    """Windows at every 15 min start offset of the points' voyages (stride 15 min)."""
    return Windows.concat([make_windows(points, offset_min=m) for m in OFFSETS_MIN])


def coverage(tmap: TrafficMap, windows: Windows, *, grid_n: int = 16) -> dict[str, Any]:
    """Share of windows whose origin / future positions lie in traffic, and of non-zero cells."""
    lat, lon = windows.lat, windows.lon
    origin = tmap.covers(lat[:, ORIGIN], lon[:, ORIGIN])
    future = {}
    for k in range(1, 5):
        ok = np.isfinite(lat[:, ORIGIN + k])
        future[f"{k}h"] = float(tmap.covers(lat[ok, ORIGIN + k], lon[ok, ORIGIN + k]).mean())
    feats = build_features(lat[:, : ORIGIN + 1], lon[:, : ORIGIN + 1], FeatureConfig(grid_n=grid_n))
    patches = tmap.patch(lat[:, ORIGIN], lon[:, ORIGIN], feats.heading, grid_n=grid_n)
    nonzero = (patches[:, 0] > 0).reshape(len(windows), -1)
    return {
        "windows": len(windows),
        "origin_in_traffic": float(origin.mean()),
        "future_in_traffic": future,
        "patch_any_traffic": float(nonzero.any(axis=1).mean()),
        "patch_cells_nonzero": float(nonzero.mean()),
    }


def time_split(points: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame, int]:
    """The NY file's points before and after the 80 % cut of its time span, and the cut."""
    ny = points.filter(pl.col("source") == NY)
    t = ny.get_column("t_s")
    t_min, t_max = int(t.min()), int(t.max())  # type: ignore[arg-type]
    cut = int(t_min + TIME_FRACTION * (t_max - t_min))
    before = ny.filter(pl.col("t_s") < cut).with_columns(pl.lit("train").alias("split"))
    after = ny.filter(pl.col("t_s") >= cut).with_columns(pl.lit("test").alias("split"))
    return before, after, cut


def cost_ms(
    tmap: TrafficMap, lat: np.ndarray, lon: np.ndarray, heading: np.ndarray, grid_n: int
) -> float:
    """Median ms of one patch call over repeats (after a warm-up)."""
    tmap.patch(lat, lon, heading, grid_n=grid_n)
    repeats = 200 if lat.size == 1 else 15
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        tmap.patch(lat, lon, heading, grid_n=grid_n, span_km=MAX_STEP_KM)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def median_ms(call: Callable[[], object], repeats: int) -> float:
    """Median ms of ``call`` over repeats (after a warm-up)."""
    call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=Path("reports/traffic-map-bench"))
    args = parser.parse_args()
    dataset = load_dataset(args.data)
    points = dataset.points
    result: dict[str, Any] = {
        "command": f"python benchmarks/bench_traffic_map.py --data {args.data} --out {args.out}",
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "offsets_min": list(OFFSETS_MIN),
    }

    # New York week, split in time.
    before, after, cut = time_split(points)
    t0 = time.perf_counter()
    tmap = build_traffic_map(before)
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ny.traffic.npz"
        tmap.save(path)
        size = path.stat().st_size
    test = windows_of(after)
    result["ny_time_split"] = {
        "cut_s": cut,
        "train_points": before.height,
        "map_cells": tmap.n_cells,
        "map_file_bytes": size,
        "build_s": build_s,
        "test": coverage(tmap, test),
        "train_windows_self": coverage(tmap, windows_of(before)),
    }

    # Leave one region out: the map of the other two files, tested on the held-out one.
    sources = sorted(points.get_column("source").unique().to_list())
    result["leave_one_region_out"] = {}
    for held in sources:
        rest = points.filter(pl.col("source") != held).with_columns(pl.lit("train").alias("split"))
        other = build_traffic_map(rest)
        held_windows = windows_of(points.filter(pl.col("source") == held))
        result["leave_one_region_out"][held] = {
            "map_cells": other.n_cells,
            "test": coverage(other, held_windows),
        }

    # All three files' training split (the shipped generic model's map, if it took one).
    full = build_traffic_map(points)
    full_bytes = len(full.to_bytes())
    result["all_files_train_split"] = {"map_cells": full.n_cells, "map_file_bytes": full_bytes}

    # Cost per call on real origins and headings (NY test windows; the map of all files).
    rng = np.random.default_rng(0)
    pick = rng.choice(len(test), size=1000, replace=len(test) < 1000)
    w = test.subset(pick)
    heading = build_features(
        w.lat[:, : ORIGIN + 1], w.lon[:, : ORIGIN + 1], FeatureConfig(grid_n=16)
    ).heading
    lat, lon = w.lat[:, ORIGIN], w.lon[:, ORIGIN]
    result["patch_cost_ms"] = {
        f"{name}_n{n}_b{b}": cost_ms(m, lat[:b], lon[:b], heading[:b], n)
        for name, m in (("ny_map", tmap), ("all_files_map", full))
        for n in (16, 8)
        for b in (1, 1000)
    }
    velocity = heading * 15.0  # km/h along each window's forward axis
    result["follow_lanes_cost_ms"] = {
        f"ny_map_b{b}": median_ms(
            lambda b=b: tmap.follow_lanes(lat[:b], lon[:b], velocity[:b]), 100 if b == 1 else 5
        )
        for b in (1, 1000)
    }
    result["load_average"] = list(os.getloadavg())

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
