"""The gated CNN-PPO retrained with and without ``vts train --traffic-map`` on one rotation.

Reads the ``vts train`` runs and ``vts export`` models of each arm and seed (folders
``<runs>/<arm>-s<seed>`` and ``<runs>/model-<arm>-s<seed>``, e.g. from the NY week time split of
the evaluation harness: ``var/rotations-fullbudget/time-NYHarbor_2020_12_first_week/dataset``),
and scores each model two ways:

- the run's own test windows (``train_log.json``: RMSE 1-4 h, the ratio to the best of constant
  velocity, dead reckoning and stay-put through the same rollout, and for the map arm the same
  model with its map channels zeroed, i.e. every vessel outside the map's coverage);
- the harness's judged replay of the rotation (``judged.pkl``: the held-out reports replayed into
  the service's window store, forecasts from ``service.forecasting.forecast_tracks``, what the API
  answers), beside the harness's cached forecasts of the priors and the 13-input prior gate
  (``forecasts-*.npz``) on the same samples.

Writes ``<out>.json`` and prints a markdown table. Reads ``var/`` (outputs of the harness and of
``vts train``), not ``../shared``.

    python benchmarks/bench_traffic_map_model.py \
        --rotation var/rotations-fullbudget/time-NYHarbor_2020_12_first_week \
        --runs var/t2/ny-time --out reports/traffic-map-model-ny-time
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from service.core.traffic_map import C_MAP
from service.predictor import OnnxPolicy
from training.evaluation.cross_region import load_judged, score

PRIORS = {
    "constant_velocity": "forecasts-constant-velocity.npz",
    "dead_reckoning": "forecasts-dead-reckoning--current-velocity.npz",
    "stay_put": "forecasts-stay-put.npz",
}
GATE = "forecasts-prior-gate.npz"


def _judged_scores(policy: OnnxPolicy, judged: Any) -> list[float]:
    from service.forecasting import forecast_tracks

    answers = forecast_tracks(tracks=judged.tracks, policy=policy)
    lat = np.array([[p.lat_deg for p in a.points] for a in answers], np.float64)
    lon = np.array([[p.lon_deg for p in a.points] for a in answers], np.float64)
    return score(lat, lon, judged.samples)


def _zeroed(policy: OnnxPolicy) -> OnnxPolicy:
    """``policy`` with every map patch zero (a vessel outside the map's coverage)."""
    grid = policy.feature_config.grid_n

    def zeros(lat: Any, lon: Any, heading: Any) -> np.ndarray:
        return np.zeros((np.asarray(lat).size, C_MAP, grid, grid), np.float32)

    policy.map_patches = zeros  # type: ignore[method-assign]
    return policy


def _ratio(values: list[float], best: list[float]) -> list[float]:
    return [float(a / b) for a, b in zip(values, best, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rotation", type=Path, required=True)
    parser.add_argument("--runs", type=Path, required=True)
    parser.add_argument("--arms", default="base,map")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    judged = load_judged(args.rotation / "judged.pkl")
    ref: dict[str, list[float]] = {}
    for name, file in {**PRIORS, "prior_gate": GATE}.items():
        z = np.load(args.rotation / file)
        ref[name] = score(z["lat"], z["lon"], judged.samples)
    best_prior = [min(ref[n][k] for n in PRIORS) for k in range(4)]
    doc: dict[str, Any] = {
        "rotation": str(args.rotation),
        "judged_samples": len(judged.origin_t_s),
        "judged_reference": ref,
        "judged_best_prior": best_prior,
        "arms": {},
    }
    for arm in args.arms.split(","):
        rows = []
        for run in sorted(args.runs.glob(f"{arm}-s*")):
            log_path = run / "train_log.json"
            model = args.runs / f"model-{run.name}" / "cnn_ppo_actor.onnx"
            if not log_path.is_file() or not model.is_file():
                continue
            log = json.loads(log_path.read_text())
            test = log["test"]
            row: dict[str, Any] = {
                "run": str(run),
                "seed": log["seed"],
                "training_time_s": log["training_time_s"]["total"],
                "test_windows": log["dataset"]["n_test_windows"],
                "test_rmse_km": test["cnn_ppo"]["rmse_km"],
                "test_over_best_baseline": test["cnn_ppo_over_best_baseline"],
                "test_baselines_rmse_km": {n: test[n]["rmse_km"] for n in PRIORS},
            }
            if "cnn_ppo_map_zeroed" in test:
                row["test_map_zeroed_rmse_km"] = test["cnn_ppo_map_zeroed"]["rmse_km"]
            policy = OnnxPolicy(model, threads=1)
            row["map_channels"] = policy.map_channels
            judged_rmse = _judged_scores(policy, judged)
            row["judged_rmse_km"] = judged_rmse
            row["judged_over_best_prior"] = _ratio(judged_rmse, best_prior)
            row["judged_over_prior_gate"] = _ratio(judged_rmse, ref["prior_gate"])
            if policy.map_channels:
                zeroed = _judged_scores(_zeroed(policy), judged)
                row["judged_map_zeroed_rmse_km"] = zeroed
            rows.append(row)
        if not rows:
            continue
        mean = {
            key: [float(x) for x in np.mean([r[key] for r in rows], axis=0)]
            for key, value in rows[0].items()
            if isinstance(value, list)
        }
        doc["arms"][arm] = {"seeds": rows, "mean": mean}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")

    def cells(v: list[float]) -> str:
        return " / ".join(f"{x:.2f}" for x in v)

    print(
        f"judged samples: {doc['judged_samples']}; best prior {cells(best_prior)}; "
        f"prior gate {cells(ref['prior_gate'])}"
    )
    for arm, block in doc["arms"].items():
        m = block["mean"]
        seeds = [r["seed"] for r in block["seeds"]]
        print(
            f"| {arm} (seeds {seeds}) | test {cells(m['test_rmse_km'])} | "
            f"/ best {cells(m['test_over_best_baseline'])} | judged {cells(m['judged_rmse_km'])}"
            f" | / best prior {cells(m['judged_over_best_prior'])} | / prior gate "
            f"{cells(m['judged_over_prior_gate'])} |"
        )
        for key in ("test_map_zeroed_rmse_km", "judged_map_zeroed_rmse_km"):
            if key in m:
                print(f"|   {key} | {cells(m[key])} |")


if __name__ == "__main__":
    main()
