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
from service.core.model_card import ActionSpec, ModelCard, sha256_file, sidecar_path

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
        action=ActionSpec(scale_km=scale_km),
    )
    card.save(sidecar_path(path))
    return card
