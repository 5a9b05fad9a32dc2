"""Traffic map from a prepared dataset: velocities, split filter, out-of-fold maps, shipping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from service.core.geodesy import from_local_km
from service.core.model_card import sha256_file
from service.core.traffic_map import CHANNELS, TrafficMap
from training.data.traffic import (
    build_traffic_map,
    map_file_for,
    out_of_fold_maps,
    point_velocities_kmh,
    ship_traffic_map,
)


def voyage(
    idx: int, lat0: float, lon0: float, *, east_kmh: float, north_kmh: float, split: str
) -> pl.DataFrame:
    """Per-minute points of one straight 3 h voyage."""
    minutes = np.arange(180)
    hours = minutes / 60.0
    lat, lon = from_local_km(lat0, lon0, east_kmh * hours, north_kmh * hours)
    return pl.DataFrame(
        {
            "voyage_idx": np.full(minutes.size, idx, np.int32),
            "t_s": (1_600_000_000 + 60 * minutes).astype(np.int64),
            "lat": lat,
            "lon": lon,
            "sog_kn": np.full(minutes.size, np.nan),
            "cog_deg": np.full(minutes.size, np.nan),
            "split": [split] * minutes.size,
        }
    )


def test_velocity_from_positions_and_from_reports() -> None:
    pts = voyage(0, 40.0, -70.0, east_kmh=6.0, north_kmh=-8.0, split="train")
    out = point_velocities_kmh(pts.reverse())  # any order in, sorted out
    assert out.get_column("t_s").is_sorted()
    np.testing.assert_allclose(out.get_column("ve_kmh").to_numpy(), 6.0, rtol=1e-2)
    np.testing.assert_allclose(out.get_column("vn_kmh").to_numpy(), -8.0, rtol=1e-2)
    reported = pts.with_columns(pl.lit(10.0).alias("sog_kn"), pl.lit(90.0).alias("cog_deg"))
    out = point_velocities_kmh(reported)
    np.testing.assert_allclose(out.get_column("ve_kmh").to_numpy(), 18.52, rtol=1e-9)
    np.testing.assert_allclose(out.get_column("vn_kmh").to_numpy(), 0.0, atol=1e-9)
    implausible = pts.with_columns(pl.lit(80.0).alias("sog_kn"), pl.lit(90.0).alias("cog_deg"))
    out = point_velocities_kmh(implausible)
    np.testing.assert_allclose(out.get_column("ve_kmh").to_numpy(), 6.0, rtol=1e-2)


def test_map_holds_the_training_split_only() -> None:
    pts = pl.concat(
        [
            voyage(0, 40.0, -70.0, east_kmh=0.0, north_kmh=15.0, split="train"),
            voyage(1, 41.0, -70.0, east_kmh=0.0, north_kmh=15.0, split="test"),
        ]
    )
    tmap = build_traffic_map(pts)
    assert tmap.covers([40.0, 41.0], [-70.0, -70.0]).tolist() == [True, False]
    both = build_traffic_map(pts, split=None)
    assert both.covers([40.0, 41.0], [-70.0, -70.0]).all()
    with pytest.raises(ValueError, match="no points"):
        build_traffic_map(pts, split="validation")


def test_out_of_fold_windows_never_see_their_own_voyage() -> None:
    # Four training voyages on separate lanes, one test voyage on voyage 0's lane.
    parts = [
        voyage(i, 40.0 + 0.5 * i, -70.0, east_kmh=0.0, north_kmh=15.0, split="train")
        for i in range(4)
    ]
    parts.append(voyage(9, 40.0, -70.0, east_kmh=0.0, north_kmh=15.0, split="test"))
    oof = out_of_fold_maps(pl.concat(parts), n_folds=2, seed=3)
    assert sorted(oof.fold_of_voyage) == [0, 1, 2, 3]
    assert oof.fold_of([0, 9]).tolist()[1] == -1
    lat = np.array([40.0 + 0.5 * i for i in range(4)] + [40.0])
    lon = np.full(5, -70.0)
    heading = np.tile([0.0, 1.0], (5, 1))
    p = oof.patch([0, 1, 2, 3, 9], lat, lon, heading, grid_n=8, span_km=8.0)
    assert p.shape == (5, len(CHANNELS), 8, 8)
    # Each training window's own lane is absent from its map; the test window sees lane 0.
    assert np.all(p[:4] == 0.0)
    assert p[4, 0].max() > 0
    full = oof.full.patch(lat, lon, heading, grid_n=8, span_km=8.0)
    np.testing.assert_array_equal(p[4], full[4])
    only = oof.patch(
        [9], lat[4:], lon[4:], heading[4:], grid_n=8, span_km=8.0, channels=["v_forward"]
    )
    np.testing.assert_array_equal(only[0, 0], full[4, CHANNELS.index("v_forward")])


def test_ship_writes_the_map_beside_the_model(tmp_path: Path) -> None:
    pts = voyage(0, 40.0, -70.0, east_kmh=5.0, north_kmh=5.0, split="train")
    tmap = build_traffic_map(pts)
    onnx_path = tmp_path / "cnn_ppo_actor.onnx"
    ref = ship_traffic_map(tmap, onnx_path, grid_n=16, span_km=20.0)
    path = map_file_for(onnx_path)
    assert path.name == ref.file == "cnn_ppo_actor.traffic.npz"
    assert ref.sha256 == sha256_file(path)
    assert ref.content_sha256 == TrafficMap.load(path).content_sha256 == tmap.content_sha256
    assert ref.channels == list(CHANNELS) and ref.cells == tmap.n_cells > 0
