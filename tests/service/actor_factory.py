"""A small but real ONNX actor for tests: the exported model's I/O, built with ``onnx.helper``.

The graph is ``tanh(flatten(features) @ W + b) * scale_km`` with fixed random weights: input
``features`` ``[B, C, N, N]`` float32, output ``action_km`` ``[B, 2]``, dynamic batch, plus its
:class:`service.core.model_card.ModelCard` sidecar with the true sha256. Tests use it until (and
beside)
the committed ``models/cnn_ppo_actor.onnx``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from service.core.features import FeatureConfig
from service.core.model_card import (
    ActionSpec,
    ModelCard,
    StateInputSpec,
    sha256_file,
    sidecar_path,
)

OPSET = 17


def build_actor(
    path: Path,
    config: FeatureConfig | None = None,
    *,
    seed: int = 0,
    scale_km: float = 5.0,
    version: str = "test-actor-1",
) -> ModelCard:
    """Write an ONNX actor to ``path`` and its sidecar beside it; return the sidecar."""
    config = config or FeatureConfig(grid_n=16)
    c, n = config.channels, config.grid_n
    rng = np.random.default_rng(seed)
    weight = (rng.standard_normal((c * n * n, 2)) * 0.5).astype(np.float32)
    bias = (rng.standard_normal(2) * 0.1).astype(np.float32)
    nodes = [
        helper.make_node("Flatten", ["features"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "W", "b"], ["logits"]),
        helper.make_node("Tanh", ["logits"], ["bounded"]),
        helper.make_node("Mul", ["bounded", "scale"], ["action_km"]),
    ]
    graph = helper.make_graph(
        nodes,
        "test_actor",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", c, n, n])],
        [helper.make_tensor_value_info("action_km", TensorProto.FLOAT, ["batch", 2])],
        initializer=[
            numpy_helper.from_array(weight, "W"),
            numpy_helper.from_array(bias, "b"),
            numpy_helper.from_array(np.array([scale_km], np.float32), "scale"),
        ],
    )
    return _save(graph, path, version, config, ActionSpec(scale_km=scale_km))


def _save(
    graph: onnx.GraphProto,
    path: Path,
    version: str,
    config: FeatureConfig,
    action: ActionSpec,
    state_input: StateInputSpec | None = None,
) -> ModelCard:
    """Check and write ``graph`` to ``path`` and its sidecar (true sha256) beside it."""
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    card = ModelCard(
        version=version,
        onnx_file=path.name,
        onnx_sha256=sha256_file(path),
        opset=OPSET,
        features=config.to_dict(),
        action=action,
        state_input=state_input,
    )
    card.save(sidecar_path(path))
    return card


def build_gated_actor(
    path: Path,
    config: FeatureConfig | None = None,
    *,
    seed: int = 0,
    correction_km: float = 1.0,
    version: str = "test-gated-actor-1",
    columns: list[str] | None = None,
    priors: list[str] | None = None,
) -> ModelCard:
    """A gated actor with the shipped model's three inputs: ``softmax(state @ Wg + bg)`` blends
    the priors ``priors_km`` ``[B, P, 2]`` and ``tanh(flatten(features) @ Wc + bc) *
    correction_km`` is added; output ``action_km`` ``[B, 2]`` (the move, feature prior none).
    ``columns`` / ``priors``: the state columns and priors its sidecar names (an earlier
    version's subset); default every one the service computes."""
    from service.core.state import PRIOR_NAMES, input_spec

    config = config or FeatureConfig(grid_n=16, prior="none")
    assert config.prior == "none", "a gated actor's output is the move itself"
    c, n = config.channels, config.grid_n
    spec = input_spec()
    if columns is not None or priors is not None:
        kept = [c for c in spec.columns if columns is None or c.name in columns]
        spec = spec.model_copy(update={"columns": kept, "priors": list(priors or PRIOR_NAMES)})
    d, p = len(spec.columns), len(spec.priors)
    rng = np.random.default_rng(seed)
    arrays = {
        "Wc": (rng.standard_normal((c * n * n, 2)) * 0.5).astype(np.float32),
        "bc": (rng.standard_normal(2) * 0.1).astype(np.float32),
        "Wg": (rng.standard_normal((d, p)) * 2.0).astype(np.float32),
        "bg": (rng.standard_normal(p) * 0.5).astype(np.float32),
        "corr": np.array([correction_km], np.float32),
        "axis1": np.array([1], np.int64),
        "axis2": np.array([2], np.int64),
    }
    nodes = [
        helper.make_node("Flatten", ["features"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "Wc", "bc"], ["c_logits"]),
        helper.make_node("Tanh", ["c_logits"], ["c_bounded"]),
        helper.make_node("Mul", ["c_bounded", "corr"], ["correction"]),
        helper.make_node("Gemm", ["state", "Wg", "bg"], ["g_logits"]),
        helper.make_node("Softmax", ["g_logits"], ["weights"], axis=1),
        helper.make_node("Unsqueeze", ["weights", "axis2"], ["weights3"]),
        helper.make_node("Mul", ["weights3", "priors_km"], ["weighted"]),
        helper.make_node("ReduceSum", ["weighted", "axis1"], ["mix"], keepdims=0),
        helper.make_node("Add", ["mix", "correction"], ["action_km"]),
    ]
    graph = helper.make_graph(
        nodes,
        "test_gated_actor",
        [
            helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", c, n, n]),
            helper.make_tensor_value_info("state", TensorProto.FLOAT, ["batch", d]),
            helper.make_tensor_value_info("priors_km", TensorProto.FLOAT, ["batch", p, 2]),
        ],
        [helper.make_tensor_value_info("action_km", TensorProto.FLOAT, ["batch", 2])],
        initializer=[numpy_helper.from_array(v, k) for k, v in arrays.items()],
    )
    return _save(
        graph,
        path,
        version,
        config,
        ActionSpec(scale_km=config.max_step_km),
        state_input=spec,
    )


def gated_reference(
    path: Path,
    maps: np.ndarray,
    state: np.ndarray,
    priors: np.ndarray,
) -> np.ndarray:
    """The gated test actor's moves computed in numpy from its own initializers."""
    init = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}
    logits = state @ init["Wg"] + init["bg"]
    w = np.exp(logits - logits.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    corr = np.tanh(maps.reshape(maps.shape[0], -1) @ init["Wc"] + init["bc"]) * init["corr"]
    return np.asarray((w[:, :, None] * priors).sum(axis=1) + corr)
