"""``vts export``: the trained CNN-PPO actor to ONNX with its JSON sidecar.

    vts export --run var/run --out models

Reads ``RUN/actor.pt`` and ``RUN/train_log.json`` (see :mod:`training.commands.train`), writes
``OUT/cnn_ppo_actor.onnx`` and ``OUT/cnn_ppo_actor.json`` (a
:class:`service.core.model_card.ModelCard`:
feature configuration, action units and scale, delta, opset, dataset manifest hash, validation
metrics, code revision, training summary), after checking the graph with ``onnx.checker`` and
ONNX Runtime against PyTorch (max abs difference <= 1e-5 km). The sidecar also carries the
``radius90_km`` table (:func:`training.evaluation.calibration.calibrate`), fitted through the
service's own forecasting on the run's validation windows, rebuilt from ``--data`` (default: the
dataset the run was trained on).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from service.core.features import FeatureConfig
from service.core.model_card import ModelCard, sidecar_path
from training.model.export import export_actor, export_gated_actor
from training.model.networks import load_actor, load_gated_actor
from training.provenance import code_revision

MODEL_FILE = "cnn_ppo_actor.onnx"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vts export``."""
    parser.add_argument("--run", type=Path, default=Path("var/run"), help="run folder of vts train")
    parser.add_argument("--out", type=Path, default=Path("models"), help="folder for the model")
    parser.add_argument(
        "--checkpoint", default="actor.pt", help="actor checkpoint in the run folder"
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="dataset for the radius90_km calibration (default: the run's dataset root)",
    )


def training_summary(log: dict[str, Any]) -> dict[str, Any]:
    """The part of a training log that travels in the sidecar."""
    ppo = log.get("ppo", {})
    return {
        "preset": log.get("preset"),
        "created_at": log.get("created_at"),
        "code_revision": log.get("code_revision"),
        "threads": log.get("threads"),
        "dataset": log.get("dataset"),
        "network_config": log.get("network_config") or log.get("gated_config"),
        "state_names": log.get("state_names"),
        "split": log.get("split"),
        "seed": log.get("seed"),
        "ablate": log.get("ablate"),
        "network_params": log.get("network_params"),
        "ppo_config": log.get("ppo_config"),
        "supervised_config": log.get("supervised_config"),
        "env": log.get("env"),
        "best_update": ppo.get("best_update"),
        "env_steps": ppo.get("env_steps"),
        "training_time_s": log.get("training_time_s"),
    }


def add_calibration(onnx_path: Path, log: dict[str, Any], data: Path | None) -> ModelCard:
    """Fit the ``radius90_km`` table on the run's validation windows and store it in the
    sidecar beside ``onnx_path``; returns the updated sidecar."""
    from service.predictor import OnnxPolicy
    from training.evaluation.calibration import (
        calibrate,
        dataset_points,
        service_forecaster,
        validation_windows,
    )

    root = data or Path(log.get("dataset", {}).get("root") or "var/dataset")
    if not (root / "manifest.json").is_file():
        raise SystemExit(
            f"vts export: no dataset at {root} to calibrate radius90_km on; pass --data with "
            "the dataset vts train used"
        )
    windows = validation_windows(root, log["preset"], holdout_source=log.get("holdout_source"))
    policy = OnnxPolicy(onnx_path)
    card = policy.card
    card.calibration = calibrate(
        service_forecaster(policy, points=dataset_points(root)),
        windows,
        source={
            "split": "validation voyages of vts train",
            "preset": log["preset"],
            "data": str(root),
            "code_revision": code_revision(),
        },
    )
    card.save(sidecar_path(onnx_path))
    return card


def run(args: argparse.Namespace) -> int:
    """Entry point of ``vts export``."""
    log = json.loads((args.run / "train_log.json").read_text())
    metrics = {
        "validation": log.get("validation", {}),
        "test": log.get("test", {}),
        "note": "autoregressive haversine errors per horizon 1..4 h (km) from vts train; "
        "reports/evaluation.json holds the evaluation of record",
    }
    onnx_path = args.out / MODEL_FILE
    common: dict[str, Any] = {
        "delta_km": log.get("delta_km"),
        "dataset_manifest_hash": log.get("dataset", {}).get("manifest_sha256"),
        "training": training_summary(log),
        "metrics": metrics,
    }
    if log.get("model") == "gated":
        gated, extra = load_gated_actor(args.run / args.checkpoint)
        feature_config = FeatureConfig.from_dict(extra.get("feature_config", log["feature_config"]))
        if log.get("traffic_map"):  # vts train --traffic-map: ship the map beside the graph
            from training.data.traffic_windows import ship_run_map

            common["traffic_map"] = ship_run_map(args.run, log["traffic_map"], onnx_path)
        card = export_gated_actor(gated, onnx_path, feature_config=feature_config, **common)
    else:
        actor, extra = load_actor(args.run / args.checkpoint)
        feature_config = FeatureConfig.from_dict(extra.get("feature_config", log["feature_config"]))
        card = export_actor(actor, onnx_path, feature_config=feature_config, **common)
    card = add_calibration(onnx_path, log, args.data)
    size_mb = onnx_path.stat().st_size / 1e6
    print(
        f"wrote {onnx_path} ({size_mb:.2f} MB, sha256 {card.onnx_sha256[:12]}, opset {card.opset}) "
        f"and {sidecar_path(onnx_path)}; ONNX Runtime vs PyTorch max abs diff "
        f"{card.metrics['onnx_vs_torch_max_abs_km']:.2e} km"
    )
    return 0
