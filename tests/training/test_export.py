"""ONNX export: ONNX Runtime against PyTorch, dynamic batch, the sidecar, and the CLI end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from service.core.features import FeatureConfig
from service.core.model_card import ModelCard, sha256_file, sidecar_path
from service.predictor import OnnxPolicy
from tests.training.cnn_ppo_data import build_dataset
from tests.training.helpers import TEST_CARD
from training.model.export import (
    INPUT_NAME,
    OPSET,
    OUTPUT_NAME,
    export_actor,
    onnx_session,
    random_valid_states,
)
from training.model.gated import gated_horizon_errors_km, window_states
from training.model.networks import Actor, NetworkConfig

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]


def _trained_looking_actor(
    config: FeatureConfig, seed: int = 0, gate: bool = False, straightness: int = 0
) -> Actor:
    """An actor whose outputs are far from zero (random weights with a larger last layer)."""
    torch.manual_seed(seed)
    actor = Actor(
        NetworkConfig(
            grid_n=config.grid_n,
            input_scale=1.7,
            scale_km=20.0,
            prior_gate=gate,
            straightness_steps=straightness,
            straightness_power=2.0,
            correction_scale=0.6 if straightness else 1.0,
        )
    )
    with torch.no_grad():
        actor.mean_head.weight.normal_(0.0, 0.5)
        actor.mean_head.bias.normal_(0.0, 0.5)
        if actor.gate_head is not None:
            actor.gate_head.bias.fill_(0.0)  # g around 0.5
    return actor.eval()


@pytest.mark.parametrize(
    ("grid_n", "gate", "straightness"),
    [(16, True, 0), (16, True, 10), (16, False, 0), (32, False, 0)],
)
def test_onnx_runtime_matches_pytorch_on_random_valid_states(
    tmp_path: Path, grid_n: int, gate: bool, straightness: int
) -> None:
    cfg = FeatureConfig(grid_n=grid_n)
    actor = _trained_looking_actor(cfg, gate=gate, straightness=straightness)
    path = tmp_path / "actor.onnx"
    card = export_actor(
        actor,
        path,
        feature_config=cfg,
        **TEST_CARD,
    )
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert model.opset_import[0].version == OPSET == card.opset
    session = onnx_session(path)
    for batch in (1, 7, 300):  # dynamic batch
        states = random_valid_states(cfg, batch, seed=batch)
        (got,) = session.run([OUTPUT_NAME], {INPUT_NAME: states})
        with torch.no_grad():
            want = actor(torch.from_numpy(states)).numpy()
        assert got.shape == (batch, 2)
        assert np.abs(want).max() > 1.0  # the comparison is not between two zeros
        torch.testing.assert_close(torch.from_numpy(got), torch.from_numpy(want), atol=1e-5, rtol=0)
        assert float(np.abs(got - want).max()) <= 1e-5


def test_sidecar_is_valid_and_loads_in_the_service(tmp_path: Path) -> None:
    cfg = FeatureConfig(grid_n=16, encoding="onehot", frame="north", prior="none")
    actor = _trained_looking_actor(cfg, seed=2)
    path = tmp_path / "m" / "cnn_ppo_actor.onnx"
    export_actor(
        actor,
        path,
        feature_config=cfg,
        delta_km=2.5,
        dataset_manifest_hash="f" * 64,
        training={"preset": "test"},
        metrics={"validation": {}},
    )
    card = ModelCard.load(sidecar_path(path))
    assert card.onnx_sha256 == sha256_file(path)
    assert card.feature_config == cfg
    assert card.action.scale_km == 20.0 and card.action.units == "km"
    assert card.delta_km == 2.5 and card.dataset_manifest_hash == "f" * 64
    assert card.metrics["onnx_vs_torch_max_abs_km"] <= 1e-5
    policy = OnnxPolicy(path)
    states = random_valid_states(cfg, 5, seed=9)
    with torch.no_grad():
        torch.testing.assert_close(
            torch.from_numpy(policy(states)), actor(torch.from_numpy(states)), atol=1e-5, rtol=0
        )


def test_vts_train_smoke_and_export_end_to_end(tmp_path: Path) -> None:
    """``vts train --preset smoke`` then ``vts export`` as subprocesses (seconds)."""
    ds = build_dataset(tmp_path)
    run_dir, models = tmp_path / "run", tmp_path / "models"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    vts = [sys.executable, "-m", "service.cli"]
    subprocess.run(
        [
            *vts,
            "train",
            "--data",
            str(ds.root),
            "--out",
            str(run_dir),
            "--preset",
            "smoke",
            "--threads",
            "1",
        ],
        check=True,
        cwd=REPO,
        env=env,
        timeout=120,
        capture_output=True,
    )
    log = json.loads((run_dir / "train_log.json").read_text())
    assert log["model"] == "gated" and log["delta_km"] > 0
    assert log["ppo"]["reward_curve"] and "mean_reward" in log["ppo"]["reward_curve"][0]
    assert len(log["test"]["cnn_ppo_over_best_baseline"]) == 4
    for key in ("supervised", "cnn_ppo", "cnn_ppo_total", "total"):
        assert log["training_time_s"][key] > 0
    subprocess.run(
        [*vts, "export", "--run", str(run_dir), "--out", str(models)],
        check=True,
        cwd=REPO,
        env=env,
        timeout=120,
        capture_output=True,
    )
    path = models / "cnn_ppo_actor.onnx"
    policy = OnnxPolicy(path)
    assert policy.card.delta_km == pytest.approx(log["delta_km"])
    assert policy.card.dataset_manifest_hash == sha256_file(ds.root / "manifest.json")
    assert policy.card.calibration is not None and "cnn-ppo" in policy.card.calibration.methods
    assert policy.state_input is not None
    w = ds.test.subset(np.arange(20))
    states = window_states(ds.points, w, policy.feature_config)
    errors = gated_horizon_errors_km(policy.act, w, states, policy.feature_config)
    assert errors.shape == (20, 4) and np.isfinite(errors[:, 0]).all()


def test_committed_model_is_small_and_matches_its_sidecar_and_log() -> None:
    path = REPO / "models" / "cnn_ppo_actor.onnx"
    if not path.is_file():
        pytest.skip("no committed model yet")
    assert path.stat().st_size < 5_000_000
    card = ModelCard.load(sidecar_path(path))
    assert card.onnx_sha256 == sha256_file(path)
    log_path = REPO / "reports" / "train-log.json"
    assert log_path.is_file(), "the committed model's training log belongs in reports/"
    log = json.loads(log_path.read_text())
    assert card.delta_km == pytest.approx(log["delta_km"])
    assert card.dataset_manifest_hash == log["dataset"]["manifest_sha256"]
    assert OnnxPolicy(path).feature_config.to_dict() == log["feature_config"]
