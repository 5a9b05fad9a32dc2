"""Forecasts with a gated actor (state vector and priors beside the rasters), end to end: the
predictor's I/O checks, forecast_tracks, and the API, against a numpy reference of the graph."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.core.features import FeatureConfig, build_features
from service.core.model_card import sidecar_path
from service.core.rollout import rollout_state
from service.core.state import INPUT_NAMES, PRIOR_NAMES, fine_track, state_vector
from service.errors import ModelError
from service.forecasting import Method, forecast_tracks
from service.predictor import OnnxPolicy
from service.window_store import Track
from tests.service.actor_factory import build_gated_actor, gated_reference
from tests.service.test_api_forecasts import MMSI, ingest, reports

CONFIG = FeatureConfig(grid_n=16, prior="none")


@pytest.fixture(scope="module")
def gated_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("gated") / "cnn_ppo_actor.onnx"
    build_gated_actor(path, CONFIG)
    return path


def _track(minutes: int = 11 * 60, sog: float | None = 9.0, cog: float = 40.0) -> Track:
    m = np.arange(0, minutes + 1, 3, dtype=np.float64)
    n = m.size
    return Track(
        mmsi=MMSI,
        t_s=1_593_475_200 + 60.0 * m,
        lat_deg=40.0 + 0.0022 * m,
        lon_deg=-73.0 + 0.0015 * m + 1e-6 * m * m,
        sog_kn=np.full(n, np.nan if sog is None else sog),
        cog_deg=np.full(n, cog),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def _reference(path: Path, track: Track) -> tuple[np.ndarray, np.ndarray]:
    f_lat, f_lon = fine_track(track.t_s, track.lat_deg, track.lon_deg)
    hist_lat, hist_lon = f_lat[None, ::12], f_lon[None, ::12]
    heading = build_features(hist_lat, hist_lon, CONFIG).heading
    state = state_vector(f_lat[None], f_lon[None], track.sog_kn[-1:], track.cog_deg[-1:], heading)

    def policy(maps: np.ndarray, st: np.ndarray, priors: np.ndarray) -> np.ndarray:
        return gated_reference(path, maps, st, priors)

    return rollout_state(hist_lat, hist_lon, state, policy, CONFIG, 4)


def test_the_gated_policy_checks_its_inputs(gated_path: Path) -> None:
    policy = OnnxPolicy(gated_path)
    assert policy.state_input is not None
    assert len(policy.state_input.columns) == len(INPUT_NAMES)
    maps = np.zeros((2, 10, 16, 16), np.float32)
    state = np.zeros((2, len(INPUT_NAMES)), np.float32)
    priors = np.ones((2, len(PRIOR_NAMES), 2), np.float32)
    got = policy.act(maps, state, priors)
    np.testing.assert_allclose(got, gated_reference(gated_path, maps, state, priors), atol=1e-5)
    with pytest.raises(ValueError, match="act"):
        policy(maps)
    with pytest.raises(ValueError):
        policy.act(maps, state[:, :5], priors)


#: What a model exported before the centroid prior (2026-12-17) names: three priors and no
#: centroid back-test columns.
EARLIER_PRIORS = ["constant_velocity", "dead_reckoning", "stay_put"]
EARLIER_COLUMNS = [n for n in INPUT_NAMES if not n.startswith("backtest_ct_")]


def test_a_model_of_an_earlier_version_reads_the_columns_and_priors_it_names(
    tmp_path: Path,
) -> None:
    path = tmp_path / "cnn_ppo_actor.onnx"
    build_gated_actor(path, CONFIG, columns=EARLIER_COLUMNS, priors=EARLIER_PRIORS)
    policy = OnnxPolicy(path)
    assert policy.state_input is not None
    assert [c.name for c in policy.state_input.columns] == EARLIER_COLUMNS
    rng = np.random.default_rng(3)
    maps = rng.random((3, 10, 16, 16)).astype(np.float32)
    state = rng.random((3, len(INPUT_NAMES))).astype(np.float32)
    priors = rng.normal(0.0, 5.0, (3, len(PRIOR_NAMES), 2)).astype(np.float32)
    # Handed everything the service computes, it reads its own columns and priors only.
    cols = [INPUT_NAMES.index(n) for n in EARLIER_COLUMNS]
    want = gated_reference(path, maps, state[:, cols], priors[:, :3])
    np.testing.assert_allclose(policy.act(maps, state, priors), want, atol=1e-5)
    np.testing.assert_allclose(policy.act(maps, state[:, cols], priors[:, :3]), want, atol=1e-5)
    # And the service forecasts with it as with the shipped model.
    answers = forecast_tracks(tracks=[_track()], policy=policy, horizon_h=4)
    assert answers[0].method == Method.CNN_PPO and len(answers[0].points) == 4


def test_a_sidecar_naming_a_column_or_prior_the_service_does_not_compute_is_refused(
    gated_path: Path, tmp_path: Path
) -> None:
    for field, value in (("columns", "speed_squared"), ("priors", "teleport")):
        bad = tmp_path / field / "cnn_ppo_actor.onnx"
        bad.parent.mkdir()
        bad.write_bytes(gated_path.read_bytes())
        card = json.loads(sidecar_path(gated_path).read_text())
        if field == "columns":
            card["state_input"]["columns"][0]["name"] = value
        else:
            card["state_input"]["priors"][-1] = value
        sidecar_path(bad).write_text(json.dumps(card))
        with pytest.raises(ModelError, match="another version"):
            OnnxPolicy(bad)


def test_a_sidecar_with_the_wrong_state_width_is_refused(gated_path: Path, tmp_path: Path) -> None:
    bad = tmp_path / "cnn_ppo_actor.onnx"
    bad.write_bytes(gated_path.read_bytes())
    card = json.loads(sidecar_path(gated_path).read_text())
    card["state_input"]["columns"] = card["state_input"]["columns"][:-1]
    sidecar_path(bad).write_text(json.dumps(card))
    with pytest.raises(ModelError, match="state"):
        OnnxPolicy(bad)


@pytest.mark.parametrize("sog", [9.0, None])
def test_forecast_tracks_runs_the_gated_rollout_on_the_fine_track(
    gated_path: Path, sog: float | None
) -> None:
    policy = OnnxPolicy(gated_path)
    track = _track(sog=sog)
    (fc,) = forecast_tracks(tracks=[track], policy=policy)
    assert fc.method is Method.CNN_PPO and fc.model_version == "test-gated-actor-1"
    lat, lon = _reference(gated_path, track)
    np.testing.assert_allclose([p.lat_deg for p in fc.points], lat[0], atol=1e-6)
    np.testing.assert_allclose([p.lon_deg for p in fc.points], lon[0], atol=1e-6)
    # a batch of vessels gives each the forecast it gets alone
    other = _track(minutes=12 * 60, sog=None)
    both = forecast_tracks(tracks=[other, track], policy=policy)
    assert [p.lat_deg for p in both[1].points] == pytest.approx([p.lat_deg for p in fc.points])


def test_the_api_serves_the_gated_model(make_client: object, gated_path: Path) -> None:
    client: TestClient = make_client(model_path=gated_path)  # type: ignore[operator]
    ingest(client, reports(MMSI, 11 * 60, every_min=3, sog=9.0, cog=40.0))
    body = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert body["method"] == "cnn-ppo" and body["model_version"] == "test-gated-actor-1"
    points = client.get(f"/v1/vessels/{MMSI}/track").json()["points"]
    stamps = [p["timestamp"].rstrip("Z") for p in points]
    t = np.array(stamps, dtype="datetime64[s]").astype(np.float64)
    track = Track(
        mmsi=MMSI,
        t_s=t,
        lat_deg=np.array([p["lat"] for p in points]),
        lon_deg=np.array([p["lon"] for p in points]),
        sog_kn=np.array([p.get("sog", np.nan) or np.nan for p in points], np.float64),
        cog_deg=np.array([p.get("cog", np.nan) or np.nan for p in points], np.float64),
        heading_deg=np.full(len(points), np.nan),
        vessel_type=None,
        nav_status=None,
    )
    lat, lon = _reference(gated_path, track)
    np.testing.assert_allclose([p["lat"] for p in body["points"]], lat[0], atol=1e-6)
    np.testing.assert_allclose([p["lon"] for p in body["points"]], lon[0], atol=1e-6)
