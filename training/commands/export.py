"""``vts export``: the trained CNN-PPO actor to ONNX with its JSON sidecar.

    vts export --run var/run --out models
    vts export --run var/run-s0 --run var/run-s1 --run var/run-s2 --out models   (seed ensemble)

A seed ensemble (:mod:`training.model.ensemble`): several ``--run`` folders of gated runs, or one
folder of ``vts train --ensemble K`` (its ``member-<i>/``), export as ONE graph whose move is the
median of the members' moves per coordinate (``--combine mean``: their mean; an ensemble run
keeps the combination its train log names), same inputs and output as one actor; the
sidecar's ``ensemble``
block names the members (run folder, seed, sha256 of their train_log.json), and the
``radius90_km`` table is fitted on the ensemble's own forecasts. One ``--run`` of a single run
exports as before.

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
import sys
from pathlib import Path
from typing import Any

from service.core.features import FeatureConfig
from service.core.model_card import ModelCard, sidecar_path
from training.model.ensemble import member_runs
from training.model.export import export_actor, export_gated_actor
from training.model.networks import load_actor, load_gated_actor
from training.provenance import code_revision

MODEL_FILE = "cnn_ppo_actor.onnx"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vts export``."""
    parser.add_argument(
        "--run",
        type=Path,
        action="append",
        default=None,
        help="run folder of vts train (default var/run); a folder of vts train --ensemble K "
        "exports its ensemble; repeat --run to export several runs as one seed ensemble",
    )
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
    parser.add_argument(
        "--combine",
        choices=("median", "mean"),
        default=None,
        help="how a seed ensemble combines its members' moves (default: what the ensemble run's "
        "train log says, else median)",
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
        run_validation_windows,
        service_forecaster,
    )

    root = data or Path(log.get("dataset", {}).get("root") or "var/dataset")
    if not (root / "manifest.json").is_file():
        raise SystemExit(
            f"vts export: no dataset at {root} to calibrate radius90_km on; pass --data with "
            "the dataset vts train used"
        )
    # the run's own validation windows: its split kind, held-out file and validation seed (a
    # seed ensemble's shared validation_seed)
    windows = run_validation_windows(root, log)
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
    """Entry point of ``vts export``: 0 on success, 2 (with a one-line message) when a run folder
    is not a ``vts train`` output."""
    runs: list[Path] = args.run or [Path("var/run")]
    for run in runs:
        if not (run / "train_log.json").is_file():
            what = "not found" if not run.exists() else "holds no train_log.json"
            print(
                f"vts export: run folder {run} {what}: give the --out folder of `vts train`",
                file=sys.stderr,
            )
            return 2
    if len(runs) > 1 or member_runs(runs[0]):
        card = export_ensemble(
            runs, args.out, checkpoint=args.checkpoint, data=args.data, combine=args.combine
        )
    else:
        card = export_run(runs[0], args.out, checkpoint=args.checkpoint, data=args.data)
    onnx_path = args.out / MODEL_FILE
    size_mb = onnx_path.stat().st_size / 1e6
    members = "" if card.ensemble is None else f"ensemble of {len(card.ensemble.members)}, "
    print(
        f"wrote {onnx_path} ({members}{size_mb:.2f} MB, sha256 {card.onnx_sha256[:12]}, opset "
        f"{card.opset}) and {sidecar_path(onnx_path)}; ONNX Runtime vs PyTorch max abs diff "
        f"{card.metrics['onnx_vs_torch_max_abs_km']:.2e} km"
    )
    return 0


def _metrics(log: dict[str, Any]) -> dict[str, Any]:
    return {
        "validation": log.get("validation", {}),
        "test": log.get("test", {}),
        "note": "autoregressive haversine errors per horizon 1..4 h (km) from vts train; "
        "reports/evaluation.json holds the evaluation of record",
    }


def export_ensemble(
    runs: list[Path],
    out: Path,
    *,
    checkpoint: str = "actor.pt",
    data: Path | None = None,
    combine: str | None = None,
) -> ModelCard:
    """One graph whose move is the median (or mean) of the members' moves
    (:mod:`training.model.ensemble`), from a ``vts train --ensemble K`` folder (``runs ==
    [folder]``) or from several gated run folders; the ``radius90_km`` table is fitted on the
    exported ensemble's own forecasts. ``combine``: a ``COMBINES`` key; None: the ensemble
    run's own (its train log), else the default (median)."""
    from training.model.ensemble import (
        DEFAULT_COMBINE,
        combine_key,
        ensemble_spec,
        load_ensemble,
    )

    source: Path | None = None
    if len(runs) == 1:
        source = runs[0]
        log = json.loads((source / "train_log.json").read_text())
        members_dirs = member_runs(source)
    else:
        for r in runs:
            if member_runs(r):
                raise SystemExit(
                    f"vts export: {r} is an ensemble run; pass it alone, or its member folders"
                )
        members_dirs = list(runs)
    if combine is None:
        block = log.get("ensemble") if source is not None else None
        combine = combine_key(block.get("combine")) if block else DEFAULT_COMBINE
    ensemble, members = load_ensemble(members_dirs, checkpoint, combine)
    logs = [m.log for m in members]
    for key in ("preset", "holdout_source"):
        if len({json.dumps(lg.get(key)) for lg in logs}) > 1:
            raise SystemExit(f"vts export: the members differ in {key}; calibration needs one")
    hashes = {lg.get("dataset", {}).get("manifest_sha256") for lg in logs}
    if len(hashes) > 1:
        raise SystemExit("vts export: the members were trained on different datasets")
    if source is None:  # members given one by one: the ensemble has no log of its own
        first = logs[0]
        # calibration on member 0's validation windows (each member drew its own split)
        log = {**first, "delta_km": float(sum(lg["delta_km"] for lg in logs) / len(logs))}
        summary = training_summary(log)
        summary["member_seeds"] = [lg.get("seed") for lg in logs]
        summary["best_update"] = [lg.get("ppo", {}).get("best_update") for lg in logs]
        summary["training_time_s"] = {"members": [lg.get("training_time_s") for lg in logs]}
        metrics: dict[str, Any] = {
            "members": [{"run": m.spec.run, **_metrics(m.log)} for m in members],
            "note": "each member's errors from its own vts train (its own validation split); "
            "radius90_km fitted on the ensemble's forecasts of member 0's validation windows; "
            "the ensemble's own scores: vts evaluate / the cross-region harness",
        }
    else:
        summary = training_summary(log)
        summary["ensemble"] = log.get("ensemble")
        metrics = _metrics(log)
        metrics["note"] += "; cnn_ppo is the ensemble, members the members"
    feature_config = FeatureConfig.from_dict(
        members[0].extra.get("feature_config", log["feature_config"])
    )
    onnx_path = out / MODEL_FILE
    export_gated_actor(
        ensemble,
        onnx_path,
        feature_config=feature_config,
        delta_km=log.get("delta_km"),
        dataset_manifest_hash=hashes.pop(),
        training=summary,
        metrics=metrics,
        ensemble=ensemble_spec(members, None if source is None else str(source), combine),
    )
    return add_calibration(onnx_path, log, data)


def export_run(
    run: Path, out: Path, *, checkpoint: str = "actor.pt", data: Path | None = None
) -> ModelCard:
    """One run folder's actor (today's ``vts export``)."""
    log = json.loads((run / "train_log.json").read_text())
    metrics = _metrics(log)
    onnx_path = out / MODEL_FILE
    common: dict[str, Any] = {
        "delta_km": log.get("delta_km"),
        "dataset_manifest_hash": log.get("dataset", {}).get("manifest_sha256"),
        "training": training_summary(log),
        "metrics": metrics,
    }
    if log.get("model") == "gated":
        gated, extra = load_gated_actor(run / checkpoint)
        feature_config = FeatureConfig.from_dict(extra.get("feature_config", log["feature_config"]))
        if log.get("traffic_map"):  # vts train --traffic-map: ship the map beside the graph
            from training.data.traffic_windows import ship_run_map

            common["traffic_map"] = ship_run_map(run, log["traffic_map"], onnx_path)
        export_gated_actor(gated, onnx_path, feature_config=feature_config, **common)
    else:
        actor, extra = load_actor(run / checkpoint)
        feature_config = FeatureConfig.from_dict(extra.get("feature_config", log["feature_config"]))
        export_actor(actor, onnx_path, feature_config=feature_config, **common)
    return add_calibration(onnx_path, log, data)
