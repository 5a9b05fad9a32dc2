"""OnnxPolicy: loads a real ONNX actor, checks its sidecar hash and I/O, batches calls."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.config import DEFAULT_MODEL_PATH
from service.core.features import FeatureConfig, build_features
from service.core.model_card import sidecar_path
from service.core.rollout import rollout
from service.errors import ModelError
from service.predictor import OnnxPolicy
from tests.service.actor_factory import build_actor


@pytest.fixture()
def actor_path(tmp_path: Path) -> Path:
    path = tmp_path / "actor.onnx"
    build_actor(path, FeatureConfig(grid_n=16))
    return path


def _maps(config: FeatureConfig, batch: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lat = 40.0 + np.cumsum(rng.normal(0.0, 0.05, (batch, config.history_steps + 1)), axis=1)
    lon = -73.0 + np.cumsum(rng.normal(0.0, 0.05, (batch, config.history_steps + 1)), axis=1)
    return build_features(lat, lon, config).maps


def test_loads_sidecar_and_matches_a_raw_session(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path, threads=1)
    assert policy.version == "test-actor-1"
    assert policy.feature_config == FeatureConfig(grid_n=16)
    maps = _maps(policy.feature_config, 7)
    raw = ort.InferenceSession(str(actor_path), providers=["CPUExecutionProvider"])
    (expected,) = raw.run(["action_km"], {"features": maps})
    got = policy(maps)
    assert got.shape == (7, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    # Bounded by the in-graph scale and not constant: the weights reach the output.
    assert np.all(np.abs(got) <= 5.0) and np.ptp(got[:, 0]) > 0


def test_batched_call_equals_single_calls(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    maps = _maps(policy.feature_config, 5)
    batched = policy(maps)
    single = np.concatenate([policy(maps[i : i + 1]) for i in range(5)])
    np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-6)
    assert policy(maps[:0]).shape == (0, 2)


def test_big_batches_run_on_the_batch_session_with_the_same_answers() -> None:
    """``batch_threads``: calls of BATCH_MIN_VESSELS or more run on a second, multi-threaded
    session; smaller calls stay on the one-thread session; the moves agree (the shipped model)."""
    from service.predictor import BATCH_MIN_VESSELS

    one = OnnxPolicy(DEFAULT_MODEL_PATH, threads=1)
    two = OnnxPolicy(DEFAULT_MODEL_PATH, threads=1, batch_threads=2)
    assert one._batch_session is one._session
    assert two._batch_session is not two._session
    assert two._for(BATCH_MIN_VESSELS - 1) is two._session
    assert two._for(BATCH_MIN_VESSELS) is two._batch_session
    spec = two.state_input
    assert spec is not None
    rng = np.random.default_rng(3)
    b = BATCH_MIN_VESSELS + 36
    maps = _maps(two.feature_config, b)
    state = rng.normal(0.0, 1.0, (b, len(spec.columns))).astype(np.float32)
    priors = rng.normal(0.0, 3.0, (b, len(spec.priors), 2)).astype(np.float32)
    np.testing.assert_allclose(
        two.act(maps, state, priors), one.act(maps, state, priors), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ModelError, match="at least 1"):
        OnnxPolicy(DEFAULT_MODEL_PATH, batch_threads=0)


def test_refuses_a_model_whose_hash_differs_from_its_sidecar(actor_path: Path) -> None:
    card_file = sidecar_path(actor_path)
    data = json.loads(card_file.read_text())
    data["onnx_sha256"] = "0" * 64
    card_file.write_text(json.dumps(data))
    with pytest.raises(ModelError, match="sha256"):
        OnnxPolicy(actor_path)


def test_refuses_a_tampered_model_file(actor_path: Path) -> None:
    actor_path.write_bytes(actor_path.read_bytes() + b"\0")
    with pytest.raises(ModelError, match="sha256"):
        OnnxPolicy(actor_path)


def test_refuses_missing_files_and_mismatched_io(tmp_path: Path, actor_path: Path) -> None:
    with pytest.raises(ModelError, match="not found"):
        OnnxPolicy(tmp_path / "nope.onnx")
    sidecar_path(actor_path).unlink()
    with pytest.raises(ModelError, match="sidecar not found"):
        OnnxPolicy(actor_path)
    other = tmp_path / "other.onnx"
    build_actor(other, FeatureConfig(grid_n=16))
    data = json.loads(sidecar_path(other).read_text())
    data["features"]["grid_n"] = 32
    sidecar_path(other).write_text(json.dumps(data))
    with pytest.raises(ModelError, match="input shape"):
        OnnxPolicy(other)


def test_rejects_states_of_the_wrong_shape(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    with pytest.raises(ValueError, match="states must be"):
        policy(np.zeros((1, 10, 32, 32), np.float32))


def test_rollout_with_the_policy_moves_vessels(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    steps = policy.feature_config.history_steps + 1
    lat = np.linspace(40.0, 40.5, steps)[None, :].repeat(3, axis=0)
    lon = np.linspace(-73.0, -72.8, steps)[None, :].repeat(3, axis=0)
    out_lat, out_lon = rollout(lat, lon, policy, policy.feature_config, 4)
    assert out_lat.shape == (3, 4) and np.all(np.isfinite(out_lon))
    assert np.all(np.diff(out_lat, axis=1) != 0)


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="committed model not exported yet")
def test_committed_model_loads_and_answers() -> None:
    policy = OnnxPolicy(DEFAULT_MODEL_PATH)
    maps = _maps(policy.feature_config, 3)
    if policy.state_input is None:
        out = policy(maps)
    else:
        state = np.zeros((3, len(policy.state_input.columns)), np.float32)
        state[:, -4] = 1.0  # forecast step 1
        # constant velocity, dead reckoning, stay-put, the centroid 2 km behind
        four = [[0.0, 10.0], [1.0, 9.0], [0.0, 0.0], [0.0, -2.0]]
        priors = np.tile(np.array(four, np.float32), (3, 1, 1))
        out = policy.act(maps, state, priors)
        assert np.all(np.abs(out[:, 1]) <= 12.0)  # a blend of the priors plus at most the bound
    assert out.shape == (3, 2) and np.all(np.isfinite(out))


def test_batch_threads_come_from_the_settings_or_the_cpus() -> None:
    from service.config import Settings
    from service.resources import batch_threads

    assert batch_threads(Settings(onnx_batch_threads=3)) == 3
    assert batch_threads(Settings(onnx_threads=2, onnx_batch_threads=1)) == 2  # never fewer
    assert 1 <= batch_threads(Settings()) <= 4


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="committed model not exported yet")
def test_refuses_a_model_whose_state_columns_are_not_the_services(tmp_path: Path) -> None:
    """A graph exported when a state column meant something else (renamed with its new
    meaning) would be fed the new quantity in the old one's place: refused by name, not
    served wrong."""
    path = tmp_path / "cnn_ppo_actor.onnx"
    path.write_bytes(DEFAULT_MODEL_PATH.read_bytes())
    data = json.loads(sidecar_path(DEFAULT_MODEL_PATH).read_text())
    assert data["state_input"] is not None
    data["state_input"]["columns"][5]["name"] = "an_older_turn_column"
    sidecar_path(path).write_text(json.dumps(data))
    with pytest.raises(ModelError, match=r"state columns.*an_older_turn_column"):
        OnnxPolicy(path)
