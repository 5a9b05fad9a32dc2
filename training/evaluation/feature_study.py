"""Feature study: raster size, encoding, frame and prior chosen by measurement.

    python -m training.evaluation.feature_study --data var/dataset --out reports/feature-study
    [--epochs 12]

For each feature configuration (one change at a time from the base: N = 32, bilinear, motion frame,
constant-velocity prior, plus N = 16 and 64, one-hot, north-up, no prior) it trains the supervised
CNN (the same network, optimiser and seed for every row), then measures

- the autoregressive 1-4 h haversine error (RMSE, mean) on the validation voyages (held out of the
  train split; the choice is made on these) and on the test split (reported, not used to choose);
- ONNX Runtime latency on one core (intra-op threads 1): one call at batch 1, one at batch 1000,
  the feature building for 1000 windows, and the whole 4-step forecast of one vessel
  (:func:`service.core.rollout.rollout`, features included), p50 and p99 over repeated calls.

Writes ``OUT.json`` and ``OUT.md``. ``--model models/cnn_ppo_actor.onnx`` only times that model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.core.ais import HISTORY_STEPS
from service.core.features import FeatureConfig, build_features
from service.core.rollout import rollout
from training.commands.train import _baseline_summaries, json_ready, make_preset
from training.evaluation.scoring import TorchPolicy, horizon_errors_km, summarise_errors
from training.model.export import export_onnx, onnx_session
from training.model.networks import NetworkConfig, count_parameters
from training.model.supervised import train_supervised_cnn

H = HISTORY_STEPS + 1


def configurations() -> list[tuple[str, FeatureConfig]]:
    """The base configuration and its one-change variants."""
    base = FeatureConfig(grid_n=32, encoding="bilinear", frame="motion", prior="constant_velocity")
    return [
        ("base: N=32 bilinear motion cv-prior", base),
        ("N=16", dataclasses.replace(base, grid_n=16)),
        ("N=64", dataclasses.replace(base, grid_n=64)),
        ("onehot (paper)", dataclasses.replace(base, encoding="onehot")),
        ("north-up frame", dataclasses.replace(base, frame="north")),
        ("no prior", dataclasses.replace(base, prior="none")),
        (
            "paper: onehot north no-prior N=32",
            FeatureConfig(grid_n=32, encoding="onehot", frame="north", prior="none"),
        ),
    ]


def _percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    arr = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(arr, 50)), "p99_ms": float(np.percentile(arr, 99))}


def measure_latency(onnx_path: Path, config: FeatureConfig, windows: Any) -> dict[str, Any]:
    """ONNX Runtime timings on one core (see the module docstring)."""
    session = onnx_session(onnx_path, threads=1)
    idx = np.arange(1000) % len(windows)
    lat, lon = windows.lat[idx, :H], windows.lon[idx, :H]
    maps_1000 = build_features(lat, lon, config).maps
    maps_1 = maps_1000[:1]

    def policy(maps: np.ndarray) -> np.ndarray:
        (out,) = session.run(["action_km"], {"features": maps})
        return np.asarray(out)

    for _ in range(20):
        policy(maps_1)
    one = []
    for _ in range(300):
        t = time.perf_counter()
        policy(maps_1)
        one.append(time.perf_counter() - t)
    batch = []
    for _ in range(10):
        t = time.perf_counter()
        policy(maps_1000)
        batch.append(time.perf_counter() - t)
    feats = []
    for _ in range(10):
        t = time.perf_counter()
        build_features(lat, lon, config)
        feats.append(time.perf_counter() - t)
    forecast_1 = []
    for i in range(300):
        t = time.perf_counter()
        rollout(lat[i % 1000 : i % 1000 + 1], lon[i % 1000 : i % 1000 + 1], policy, config, 4)
        forecast_1.append(time.perf_counter() - t)
    forecast_1000 = []
    for _ in range(3):
        t = time.perf_counter()
        rollout(lat, lon, policy, config, 4)
        forecast_1000.append(time.perf_counter() - t)
    return {
        "onnx_call_batch1": _percentiles_ms(one),
        "onnx_call_batch1000": _percentiles_ms(batch),
        "features_batch1000": _percentiles_ms(feats),
        "forecast_4h_one_vessel": _percentiles_ms(forecast_1),
        "forecast_4h_1000_vessels": _percentiles_ms(forecast_1000),
        "onnx_bytes": onnx_path.stat().st_size,
    }


def run_study(data: Path, epochs: int, threads: int) -> dict[str, Any]:
    """Train and measure every configuration; returns the study as a JSON-ready dict."""
    from training.commands.train import _load_windows
    from training.data.dataset import load_dataset

    torch.set_num_threads(threads)
    preset = make_preset("full")
    ds = load_dataset(data)
    fit, _, val, test = _load_windows(ds, preset)
    sup_cfg = dataclasses.replace(preset.supervised, epochs=epochs, patience=3)
    rows = []
    for name, cfg in configurations():
        net = NetworkConfig(in_channels=cfg.channels, grid_n=cfg.grid_n, **preset.network)
        res = train_supervised_cnn(
            fit, sup_cfg, feature_config=cfg, network_config=net, val_windows=val
        )
        policy = TorchPolicy(res.actor)
        v = summarise_errors(horizon_errors_km(policy, val, cfg))
        te = summarise_errors(horizon_errors_km(policy, test, cfg))
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "actor.onnx"
            export_onnx(res.actor, path)
            latency = measure_latency(path, cfg, test)
        row = {
            "name": name,
            "features": cfg.to_dict(),
            "params": count_parameters(res.actor),
            "train_time_s": res.train_time_s,
            "best_epoch": res.best_epoch,
            "val": v,
            "test": te,
            "latency": latency,
        }
        rows.append(row)
        print(
            f"{name}: val RMSE {[round(x, 2) for x in v['rmse_km']]} test RMSE "
            f"{[round(x, 2) for x in te['rmse_km']]} km; ONNX b1 "
            f"{latency['onnx_call_batch1']['p50_ms']:.3f} ms, b1000 "
            f"{latency['onnx_call_batch1000']['p50_ms']:.1f} ms",
            flush=True,
        )
    return {
        "command": f"python -m training.evaluation.feature_study --data {data} --epochs {epochs}",
        "supervised_config": sup_cfg.to_dict(),
        "network": preset.network or "NetworkConfig defaults",
        "threads_training": threads,
        "threads_onnx": 1,
        "n_fit_windows": len(fit),
        "n_val_windows": len(val),
        "n_test_windows": len(test),
        "baselines": {"val": _baseline_summaries(val), "test": _baseline_summaries(test)},
        "rows": rows,
    }


def _fmt(xs: list[float]) -> str:
    return " / ".join(f"{x:.2f}" for x in xs)


def write_markdown(study: dict[str, Any], path: Path) -> None:
    """The study as a Markdown table."""
    lines = [
        "# Feature study: raster size, encoding, frame, prior",
        "",
        f"Command: `{study['command']}`. Supervised CNN per configuration (same network, "
        f"optimiser, seed; {study['n_fit_windows']} fit windows, early stopping on "
        f"{study['n_val_windows']} validation windows); errors are autoregressive haversine "
        f"RMSE at 1 / 2 / 3 / 4 h in km; latency is ONNX Runtime on one core (p50 ms; p99 in the "
        "JSON). The choice is made on the validation voyages; test is reported only.",
        "",
        "| configuration | val RMSE km | test RMSE km | test mean km | ONNX b1 ms | ONNX b1000 ms "
        "| features b1000 ms | 4 h forecast 1 vessel p99 ms | 1000 vessels ms |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for kind in ("constant_velocity", "stay_put"):
        v = study["baselines"]["val"][kind]
        t = study["baselines"]["test"][kind]
        lines.append(
            f"| {kind} (baseline) | {_fmt(v['rmse_km'])} | {_fmt(t['rmse_km'])} | "
            f"{_fmt(t['mean_km'])} | | | | | |"
        )
    for r in study["rows"]:
        lat = r["latency"]
        lines.append(
            f"| {r['name']} | {_fmt(r['val']['rmse_km'])} | {_fmt(r['test']['rmse_km'])} | "
            f"{_fmt(r['test']['mean_km'])} | {lat['onnx_call_batch1']['p50_ms']:.3f} | "
            f"{lat['onnx_call_batch1000']['p50_ms']:.1f} | "
            f"{lat['features_batch1000']['p50_ms']:.1f} | "
            f"{lat['forecast_4h_one_vessel']['p99_ms']:.2f} | "
            f"{lat['forecast_4h_1000_vessels']['p50_ms']:.0f} |"
        )
    lines += ["", study.get("conclusion", ""), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    """Command line of the study."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=Path("reports/feature-study"))
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        help="only time this exported model (ONNX + sidecar) on the test windows and print JSON",
    )
    args = parser.parse_args()
    if args.model is not None:
        from service.core.model_card import ModelCard, sidecar_path
        from training.data.dataset import load_dataset

        card = ModelCard.load(sidecar_path(args.model))
        test = load_dataset(args.data).test
        import os

        load_before = os.getloadavg()[0]
        timings = measure_latency(args.model, card.feature_config, test)
        doc = {
            "model": str(args.model),
            "version": card.version,
            "command": f"python -m training.evaluation.feature_study --data {args.data} --model "
            f"{args.model}",
            "load_average_1min": [load_before, os.getloadavg()[0]],
            "cpu_count": os.cpu_count(),
            **timings,
        }
        print(json.dumps(doc, indent=1))
        return
    study = run_study(args.data, args.epochs, args.threads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(json_ready(study), indent=1) + "\n")
    write_markdown(study, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
