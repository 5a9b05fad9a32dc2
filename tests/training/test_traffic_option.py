"""``vts train --traffic-map``: the map's patches as extra raster channels of the gated actor.

ONNX Runtime against PyTorch with map channels, the service's rollout reading the shipped map at
every rolled step (and, outside the map's coverage, giving exactly the forecast of zeroed map
channels), the out-of-fold patches and map dropout of training windows, and a smoke
``vts train --traffic-map`` / ``vts export`` end to end whose model the service forecasts with.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from service.core.features import FeatureConfig, build_features
from service.core.geodesy import from_local_km
from service.core.rollout import rollout_state
from service.core.state import fine_track, state_vector
from service.core.traffic_map import C_MAP, CHANNELS, TrafficMap
from service.forecasting import Method, forecast_tracks
from service.predictor import OnnxPolicy
from service.window_store import Track
from tests.training.helpers import TEST_CARD
from training.data.dataset import load_dataset
from training.data.prepare import PrepareConfig, prepare
from training.data.readers import tracktable_paths
from training.data.traffic import out_of_fold_maps, ship_traffic_map
from training.data.traffic_windows import (
    MIRROR_NEGATE,
    WindowMapPatches,
    map_points,
    zero_patches,
)
from training.model.export import export_gated_actor, gated_onnx_outputs, random_valid_inputs
from training.model.gated import gated_horizon_errors_km, mirror_batch, window_states
from training.model.networks import GatedActor, GatedConfig

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]
CONFIG = FeatureConfig(grid_n=16, prior="none")
MMSI = 366_000_001


def _track(lat0: float = 40.0, lon0: float = -73.0, minutes: int = 11 * 60) -> Track:
    m = np.arange(0, minutes + 1, 3, dtype=np.float64)
    n = m.size
    return Track(
        mmsi=MMSI,
        t_s=1_593_475_200 + 60.0 * m,
        lat_deg=lat0 + 0.0022 * m,
        lon_deg=lon0 + 0.0015 * m + 1e-6 * m * m,
        sog_kn=np.full(n, 9.0),
        cog_deg=np.full(n, 40.0),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def _lane_map() -> TrafficMap:
    """Traffic along and across the test track's waters (around 40-42 N, 73 W)."""
    s = np.arange(-150.0, 150.0, 0.25)
    lat1, lon1 = from_local_km(41.0, -72.5, np.zeros_like(s), s)
    lat2, lon2 = from_local_km(41.0, -72.5, s, np.zeros_like(s))
    return TrafficMap.build(
        np.concatenate([lat1, lat2]),
        np.concatenate([lon1, lon2]),
        np.concatenate([np.zeros_like(s), np.full_like(s, 25.0)]),
        np.concatenate([np.full_like(s, 20.0), np.zeros_like(s)]),
    )


@pytest.fixture(scope="module")
def map_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[GatedActor, Path]:
    torch.manual_seed(3)
    actor = GatedActor(GatedConfig(in_channels=CONFIG.channels + C_MAP, correction_km=3.0))
    with torch.no_grad():
        actor.gate_head.weight.normal_(0.0, 0.5)
        actor.correction_head.weight.normal_(0.0, 0.5)
    actor.eval()
    path = tmp_path_factory.mktemp("map-model") / "cnn_ppo_actor.onnx"
    ref = ship_traffic_map(_lane_map(), path, grid_n=CONFIG.grid_n, span_km=CONFIG.span_km)
    export_gated_actor(
        actor,
        path,
        feature_config=CONFIG,
        **TEST_CARD,
        traffic_map=ref,
    )
    return actor, path


def _inputs(policy: OnnxPolicy, batch: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random valid rasters, state and priors with real patches of the policy's map."""
    maps, state, priors = random_valid_inputs(CONFIG, batch, seed=seed)
    rng = np.random.default_rng(seed)
    lat = rng.uniform(40.0, 42.0, batch)
    lon = rng.uniform(-74.5, -70.5, batch)
    angle = rng.uniform(-np.pi, np.pi, batch)
    heading = np.stack([np.sin(angle), np.cos(angle)], axis=1)
    patches = policy.map_patches(lat, lon, heading)
    assert patches is not None and patches.shape == (batch, C_MAP, 16, 16)
    return np.concatenate([maps, patches], axis=1), state, priors


def test_onnx_runtime_matches_pytorch_with_map_channels(
    map_model: tuple[GatedActor, Path],
) -> None:
    actor, path = map_model
    policy = OnnxPolicy(path)
    assert policy.map_channels == C_MAP and policy.traffic_map is not None
    for batch in (1, 7, 300):
        maps, state, priors = _inputs(policy, batch, seed=batch)
        assert float(np.abs(maps[:, CONFIG.channels :]).max()) > 0.1  # the patches see traffic
        got = gated_onnx_outputs(path, maps, state, priors)
        with torch.no_grad():
            want = actor(torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors))
        torch.testing.assert_close(torch.from_numpy(got), want, atol=1e-5, rtol=0)
        np.testing.assert_allclose(policy.act(maps, state, priors), got, atol=1e-6)
        zeroed = maps.copy()
        zeroed[:, CONFIG.channels :] = 0.0
        # the map channels change the move (the comparison is not of an input the graph ignores)
        assert float(np.abs(gated_onnx_outputs(path, zeroed, state, priors) - got).max()) > 1e-3


def _rollout(policy: OnnxPolicy, track: Track, patches: object) -> tuple[np.ndarray, np.ndarray]:
    f_lat, f_lon = fine_track(track.t_s, track.lat_deg, track.lon_deg)
    hist_lat, hist_lon = f_lat[None, ::12], f_lon[None, ::12]
    heading = build_features(hist_lat, hist_lon, CONFIG).heading
    state = state_vector(f_lat[None], f_lon[None], track.sog_kn[-1:], track.cog_deg[-1:], heading)
    return rollout_state(hist_lat, hist_lon, state, policy.act, CONFIG, 4, patches)  # type: ignore[arg-type]


def test_the_service_reads_the_map_each_step_and_outside_it_the_zeroed_map_forecast(
    map_model: tuple[GatedActor, Path],
) -> None:
    _actor, path = map_model
    policy = OnnxPolicy(path)
    inside, outside = _track(), _track(lat0=-30.0, lon0=10.0)
    assert policy.traffic_map is not None
    origin = policy.map_patches([inside.lat_deg[-1]], [inside.lon_deg[-1]], [[0.0, 1.0]])
    assert origin is not None and np.any(origin != 0.0)  # the vessel sails in mapped waters
    fc_in, fc_out = forecast_tracks(tracks=[inside, outside], policy=policy)
    assert fc_in.method is Method.CNN_PPO and fc_out.method is Method.CNN_PPO
    got_in = np.array([[p.lat_deg, p.lon_deg] for p in fc_in.points])
    got_out = np.array([[p.lat_deg, p.lon_deg] for p in fc_out.points])
    lat, lon = _rollout(policy, inside, policy.map_patches)
    np.testing.assert_allclose(got_in, np.stack([lat[0], lon[0]], 1), atol=1e-9)
    z_lat, z_lon = _rollout(policy, inside, zero_patches(CONFIG.grid_n))
    assert np.abs(np.stack([z_lat[0], z_lon[0]], 1) - got_in).max() > 1e-4  # the map is read
    # outside the map's coverage: exactly the forecast with the map channels zeroed
    o_lat, o_lon = _rollout(policy, outside, zero_patches(CONFIG.grid_n))
    np.testing.assert_array_equal(got_out, np.stack([o_lat[0], o_lon[0]], 1))


def _points(n_voyages: int = 10) -> pl.DataFrame:
    rows = []
    for v in range(n_voyages):
        m = np.arange(0, 13 * 60, 1.0)
        lat, lon = from_local_km(40.0 + 0.01 * v, -73.0, 0.2 * m / 60.0 * v, 0.3 * m / 60.0)
        rows.append(
            pl.DataFrame(
                {
                    "voyage_idx": np.full(m.size, v, np.int64),
                    "t_s": 1_600_000_000 + 60.0 * m + 3600.0 * v,
                    "lat": lat,
                    "lon": lon,
                    "split": ["train" if v < 8 else "test"] * m.size,
                }
            )
        )
    return pl.concat(rows)


def test_training_windows_read_out_of_fold_maps_with_map_dropout() -> None:
    points = _points()
    oof = out_of_fold_maps(map_points(points), n_folds=4, seed=0)
    voyages = np.array([0, 1, 2, 3, 4, 5, 6, 7], np.int64)
    lat, lon = np.full(8, 40.03), np.full(8, -73.0)
    heading = np.tile([[0.0, 1.0]], (8, 1))
    fit = WindowMapPatches.of(oof, voyages, grid_n=8, span_km=20.0, dropout=0.5, seed=1)
    got = fit(lat, lon, heading)
    assert 0 < int((~fit.keep).sum()) < 8
    for i, v in enumerate(voyages):
        if not fit.keep[i]:
            assert np.all(got[i] == 0.0)  # map dropout: what a vessel outside coverage sees
            continue
        own = oof.maps[oof.fold_of([v])[0]].patch(
            lat[:1], lon[:1], heading[:1], grid_n=8, span_km=20.0
        )
        np.testing.assert_array_equal(got[i], own[0])
        assert np.any(own[0] != 0.0)
    # rows() gives the same patches for a subset, in that order
    np.testing.assert_array_equal(fit.rows([5, 2])(lat[:2], lon[:2], heading[:2]), got[[5, 2]])
    # the time split maps only the points before the cut
    cut = float(np.median(points.get_column("t_s").to_numpy()))
    frame = map_points(points, split="time", cut_s=cut)
    assert (frame.filter(pl.col("split") == "train").get_column("t_s") < cut).all()
    assert (frame.filter(pl.col("split") == "test").get_column("t_s") >= cut).all()


def test_mirroring_negates_the_right_handed_map_channels() -> None:
    maps = torch.rand(2, CONFIG.channels + C_MAP, 16, 16)
    state, priors, y = torch.zeros(2, 21), torch.zeros(2, 3, 2), torch.zeros(2, 2)
    negate = tuple(CONFIG.channels + c for c in MIRROR_NEGATE)
    out, *_ = mirror_batch(maps, state, priors, y, torch.tensor([True, False]), negate)
    for c in range(C_MAP):
        want = maps[0, CONFIG.channels + c].flip(-1)
        if CHANNELS[c] in ("v_right", "lane_sin2"):
            want = -want
        torch.testing.assert_close(out[0, CONFIG.channels + c], want)
    torch.testing.assert_close(out[1], maps[1])


def test_vts_train_traffic_map_smoke_exports_the_map_and_the_service_forecasts(
    tmp_path: Path,
) -> None:
    """``vts train --preset smoke --split time --traffic-map`` and ``vts export`` (seconds)."""
    vb = [p for p in tracktable_paths() if "VirginiaBeach" in p.name]
    data = tmp_path / "dataset"
    prepare(PrepareConfig(source="tracktable", inputs=tuple(vb)), data, progress=lambda _l: None)
    run_dir, models = tmp_path / "run", tmp_path / "models"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    vts = [sys.executable, "-m", "service.cli"]
    train = ["train", "--data", str(data), "--out", str(run_dir), "--preset", "smoke"]
    for args in (
        [*train, "--threads", "1", "--split", "time", "--traffic-map"],
        ["export", "--run", str(run_dir), "--out", str(models)],
    ):
        subprocess.run(
            [*vts, *args], check=True, cwd=REPO, env=env, timeout=180, capture_output=True
        )
    log = json.loads((run_dir / "train_log.json").read_text())
    assert log["traffic_map"]["channels"] == list(CHANNELS) and log["traffic_map"]["cells"] > 0
    assert log["gated_config"]["in_channels"] == CONFIG.channels + C_MAP
    assert len(log["test"]["cnn_ppo_map_zeroed"]["rmse_km"]) == 4
    path = models / "cnn_ppo_actor.onnx"
    policy = OnnxPolicy(path)
    assert policy.map_channels == C_MAP and policy.traffic_map is not None
    assert policy.card.traffic_map is not None
    assert policy.traffic_map.content_sha256 == log["traffic_map"]["content_sha256"]
    assert (models / policy.card.traffic_map.file).is_file()
    ds = load_dataset(data)
    w = ds.test.subset(np.arange(min(20, len(ds.test))))
    states = window_states(ds.points, w, policy.feature_config)
    errors = gated_horizon_errors_km(
        policy.act, w, states, policy.feature_config, map_patches=policy.map_patches
    )
    assert np.isfinite(errors[:, 0]).all()
    # the service forecasts a vessel in these waters through the map
    first = ds.points.filter(pl.col("voyage_idx") == int(w.voyage_idx[0])).sort("t_s")
    track = Track(
        mmsi=MMSI,
        t_s=first.get_column("t_s").to_numpy().astype(np.float64),
        lat_deg=first.get_column("lat").to_numpy(),
        lon_deg=first.get_column("lon").to_numpy(),
        sog_kn=first.get_column("sog_kn").to_numpy().astype(np.float64),
        cog_deg=first.get_column("cog_deg").to_numpy().astype(np.float64),
        heading_deg=np.full(first.height, np.nan),
        vessel_type=None,
        nav_status=None,
    )
    (fc,) = forecast_tracks(tracks=[track], policy=policy)
    assert fc.method is Method.CNN_PPO and len(fc.points) == 4
