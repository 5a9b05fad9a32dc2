"""OnnxPolicy with a traffic map beside the model: loaded, verified like the ONNX file, sampled."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.core.features import FeatureConfig
from service.core.geodesy import from_local_km
from service.core.model_card import ModelCard, TrafficMapRef, sha256_file, sidecar_path
from service.core.traffic_map import CHANNELS, TrafficMap
from service.errors import ModelError
from service.predictor import OnnxPolicy
from tests.service.actor_factory import build_actor

MAP_FILE = "actor.traffic.npz"


def _lane_map() -> TrafficMap:
    s = np.arange(-40.0, 40.0, 0.1)
    lat, lon = from_local_km(40.0, -73.0, np.zeros_like(s), s)
    return TrafficMap.build(lat, lon, np.zeros_like(s), np.full_like(s, 20.0))


def _attach(actor_path: Path, tmap: TrafficMap, channels: list[str]) -> None:
    map_path = actor_path.parent / MAP_FILE
    tmap.save(map_path)
    card_file = sidecar_path(actor_path)
    card = ModelCard.load(card_file)
    card.traffic_map = TrafficMapRef(
        file=MAP_FILE,
        sha256=sha256_file(map_path),
        content_sha256=tmap.content_sha256,
        channels=channels,
        grid_n=8,
        span_km=8.0,
        cells=tmap.n_cells,
    )
    card.save(card_file)


@pytest.fixture()
def actor_path(tmp_path: Path) -> Path:
    path = tmp_path / "actor.onnx"
    build_actor(path, FeatureConfig(grid_n=16))
    return path


def test_a_model_without_a_map_has_none(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    assert policy.traffic_map is None
    assert policy.map_patches([40.0], [-73.0], [[0.0, 1.0]]) is None


def test_the_sidecar_map_is_loaded_and_sampled_in_its_channel_order(actor_path: Path) -> None:
    tmap = _lane_map()
    _attach(actor_path, tmap, ["v_forward", "density"])
    policy = OnnxPolicy(actor_path)
    assert policy.traffic_map is not None
    assert policy.traffic_map.content_sha256 == tmap.content_sha256
    lat, lon, heading = [40.0, 10.0], [-73.0, 10.0], [[0.0, 1.0], [0.0, 1.0]]
    patches = policy.map_patches(lat, lon, heading)
    assert patches is not None and patches.shape == (2, 2, 8, 8)
    full = tmap.patch(lat, lon, heading, grid_n=8, span_km=8.0)
    np.testing.assert_array_equal(patches[:, 0], full[:, CHANNELS.index("v_forward")])
    np.testing.assert_array_equal(patches[:, 1], full[:, CHANNELS.index("density")])
    assert patches[0, 1].max() > 0 and np.all(patches[1] == 0.0)


def test_refuses_a_map_whose_hash_differs_from_the_sidecar(actor_path: Path) -> None:
    _attach(actor_path, _lane_map(), list(CHANNELS))
    s = np.arange(-40.0, 40.0, 0.1)
    lat, lon = from_local_km(41.0, -73.0, s, np.zeros_like(s))
    TrafficMap.build(lat, lon, np.zeros_like(s), np.zeros_like(s)).save(
        actor_path.parent / MAP_FILE
    )
    with pytest.raises(ModelError, match="do not belong together"):
        OnnxPolicy(actor_path)


def test_refuses_a_missing_map_and_unknown_channels(actor_path: Path) -> None:
    _attach(actor_path, _lane_map(), list(CHANNELS))
    (actor_path.parent / MAP_FILE).unlink()
    with pytest.raises(ModelError, match="traffic map not found"):
        OnnxPolicy(actor_path)
    _attach(actor_path, _lane_map(), ["density", "depth"])
    with pytest.raises(ModelError, match="unknown traffic-map channels"):
        OnnxPolicy(actor_path)


def test_a_sidecar_with_a_map_entry_round_trips_as_json(actor_path: Path) -> None:
    _attach(actor_path, _lane_map(), list(CHANNELS))
    data = json.loads(sidecar_path(actor_path).read_text())
    assert data["traffic_map"]["file"] == MAP_FILE
    assert (
        ModelCard.model_validate(data).traffic_map
        == ModelCard.load(sidecar_path(actor_path)).traffic_map
    )
