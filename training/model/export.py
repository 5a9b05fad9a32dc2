"""Export of the trained actor to ONNX with its :class:`service.core.model_card.ModelCard` sidecar.

The graph is :class:`DeterministicActor`: the actor's input scaling, C1/C2/F1 backbone and the
tanh-bounded mean times ``scale_km`` (the Gaussian's spread is for training only). Input
``features`` ``[batch, C, N, N]`` float32, output ``action_km`` ``[batch, 2]`` float32 (right,
forward km in the window's frame, a correction to the feature prior), batch dimension dynamic. The
graph is checked with :func:`onnx.checker.check_model` and compared with PyTorch under ONNX Runtime
on random valid states before the sidecar is written.
"""

from __future__ import annotations

import datetime as dt
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnx
import onnxruntime as ort
import torch
from torch import nn

from service.core.features import FeatureConfig, build_features
from service.core.geodesy import from_local_km
from service.core.model_card import ActionSpec, ModelCard, sha256_file, sidecar_path
from service.errors import ModelError
from training.model.networks import Actor
from training.provenance import code_revision

#: ONNX operator set of the exported graph.
OPSET = 17
INPUT_NAME = "features"
OUTPUT_NAME = "action_km"


class DeterministicActor(nn.Module):
    """The served policy: states ``[B, C, N, N]`` -> deterministic actions ``[B, 2]`` km."""

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``tanh(mean head) * scale_km`` of the scaled input."""
        out: torch.Tensor = self.actor.mean(features)
        return out


def random_valid_states(
    config: FeatureConfig, count: int, seed: int = 0
) -> npt.NDArray[np.float32]:
    """``[count, C, N, N]`` states of random tracks (speeds 0-30 kn, turns of any size)."""
    rng = np.random.default_rng(seed)
    steps = config.history_steps
    speed = rng.uniform(0.0, config.max_step_km, (count, 1))
    course = rng.uniform(-np.pi, np.pi, (count, 1)) + np.cumsum(
        rng.normal(0.0, 0.4, (count, steps)), axis=1
    )
    east = speed * np.sin(course) * rng.uniform(0.5, 1.2, (count, steps))
    north = speed * np.cos(course) * rng.uniform(0.5, 1.2, (count, steps))
    lat = np.empty((count, steps + 1))
    lon = np.empty((count, steps + 1))
    lat[:, 0] = rng.uniform(-60.0, 60.0, count)
    lon[:, 0] = rng.uniform(-180.0, 180.0, count)
    for k in range(steps):
        lat[:, k + 1], lon[:, k + 1] = from_local_km(lat[:, k], lon[:, k], east[:, k], north[:, k])
    return build_features(lat, lon, config).maps


def onnx_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU ONNX Runtime session with ``threads`` intra-op threads (the service's settings)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def export_onnx(actor: Actor, path: Path, *, opset: int = OPSET) -> None:
    """Write ``actor``'s deterministic policy to ``path`` and check the graph."""
    module = DeterministicActor(actor).eval()
    cfg = actor.config
    dummy = torch.zeros(2, cfg.in_channels, cfg.grid_n, cfg.grid_n)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module,
            (dummy,),
            str(path),
            dynamo=False,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=opset,
            do_constant_folding=True,
        )
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)


def max_abs_difference(actor: Actor, path: Path, states: npt.NDArray[np.float32]) -> float:
    """Largest |ONNX Runtime - PyTorch| action component over ``states``, km."""
    with torch.no_grad():
        expected = actor.eval().mean(torch.from_numpy(states)).numpy()
    (got,) = onnx_session(path).run([OUTPUT_NAME], {INPUT_NAME: states})
    return float(np.max(np.abs(np.asarray(got) - expected)))


def export_actor(
    actor: Actor,
    onnx_path: Path,
    *,
    feature_config: FeatureConfig,
    delta_km: float | None,
    dataset_manifest_hash: str | None,
    training: dict[str, Any],
    metrics: dict[str, Any],
    tolerance_km: float = 1e-4,
) -> ModelCard:
    """Export ``actor`` to ``onnx_path``, verify it, and write its sidecar; returns the sidecar.

    ``tolerance_km`` (10 cm) leaves room for float32 rounding in the straightness keep factor
    (sums over every cell of ten maps, raised to straightness_power = 8: about 4e-5 km seen);
    an export error is orders of magnitude larger.

    Raises:
        ModelError: ONNX Runtime disagrees with PyTorch by more than ``tolerance_km``.
    """
    assert actor.config.grid_n == feature_config.grid_n, "actor and features disagree on grid_n"
    assert actor.config.in_channels == feature_config.channels, "actor and features disagree on C"
    export_onnx(actor, onnx_path)
    states = random_valid_states(feature_config, 64)
    diff = max_abs_difference(actor, onnx_path, states)
    if diff > tolerance_km:
        raise ModelError(f"ONNX Runtime differs from PyTorch by {diff:.3g} km > {tolerance_km}")
    digest = sha256_file(onnx_path)
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    card = ModelCard(
        version=f"cnn-ppo-{now:%Y%m%d}-{digest[:8]}",
        onnx_file=onnx_path.name,
        onnx_sha256=digest,
        opset=OPSET,
        input_name=INPUT_NAME,
        output_name=OUTPUT_NAME,
        features=feature_config.to_dict(),
        action=ActionSpec(scale_km=float(actor.config.scale_km)),
        delta_km=delta_km,
        dataset_manifest_hash=dataset_manifest_hash,
        metrics={**metrics, "onnx_vs_torch_max_abs_km": diff},
        code_revision=code_revision(),
        created_at=now.isoformat().replace("+00:00", "Z"),
        training=training,
    )
    card.save(sidecar_path(onnx_path))
    return card
