"""ONNX Runtime cost of the served model: one call per forecast step, and a whole forecast.

    python benchmarks/bench_model_latency.py [--model models/cnn_ppo_actor.onnx]

Measures, on one intra-op thread (the service's default), the model's ONNX call at batch 1 and
batch 1000 with the inputs the service builds (rasters, state vector, priors of random tracks) and
a 4 h forecast of one vessel through ``service.forecasting.forecast_tracks`` (fine track, state,
four steps); writes ``reports/model-latency.{json,md}``. The budget (issue 8): at most 0.3 ms per
step at batch 1 and a model under 5 MB. The load average is recorded: the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.features import FeatureConfig  # noqa: E402
from service.forecasting import forecast_tracks  # noqa: E402
from service.predictor import OnnxPolicy  # noqa: E402
from service.window_store import Track  # noqa: E402
from training.model.export import random_valid_inputs  # noqa: E402


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def timed(fn: object, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()  # type: ignore[operator]
        out.append(time.perf_counter() - start)
    return out


def one_track() -> Track:
    m = np.arange(0, 11 * 60 + 1, 3, dtype=np.float64)
    n = m.size
    return Track(
        mmsi=367_000_001,
        t_s=1_593_475_200 + 60.0 * m,
        lat_deg=40.0 + 0.0022 * m,
        lon_deg=-73.0 + 0.0015 * m + 1e-6 * m * m,
        sog_kn=np.full(n, 9.0),
        cog_deg=np.full(n, 40.0),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "models" / "cnn_ppo_actor.onnx")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "model-latency")
    args = parser.parse_args()
    policy = OnnxPolicy(args.model, threads=1)
    config: FeatureConfig = policy.feature_config
    assert policy.state_input is not None, "this benchmark is for the gated (state-input) model"
    b1 = random_valid_inputs(config, 1, seed=1)
    b1000 = random_valid_inputs(config, 1000, seed=2)
    for _ in range(50):
        policy.act(*b1)
    one = timed(lambda: policy.act(*b1), 2000)
    batch = timed(lambda: policy.act(*b1000), 50)
    track = one_track()
    forecast_tracks(tracks=[track], policy=policy)
    forecast = timed(lambda: forecast_tracks(tracks=[track], policy=policy), 300)
    doc = {
        "command": "python benchmarks/bench_model_latency.py",
        "model": str(args.model.relative_to(REPO))
        if args.model.is_relative_to(REPO)
        else str(args.model),
        "version": policy.version,
        "model_bytes": args.model.stat().st_size,
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "onnx_threads": 1,
        "onnx_call_batch1": percentiles_ms(one),
        "onnx_call_batch1000": percentiles_ms(batch),
        "forecast_4h_one_vessel": percentiles_ms(forecast),
        "budget": {"per_step_batch1_ms": 0.3, "model_bytes": 5_000_000},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [
        "# Served model: ONNX Runtime cost",
        "",
        f"`{doc['command']}` on {doc['model']} ({doc['version']}, {doc['model_bytes']:,} bytes); "
        f"one intra-op thread; load average {doc['load_average_1min']:.1f} on "
        f"{doc['cpu_count']} shared cores.",
        "",
        "| what | p50 ms | p99 ms |",
        "| --- | --- | --- |",
    ]
    for key in ("onnx_call_batch1", "onnx_call_batch1000", "forecast_4h_one_vessel"):
        lines.append(f"| {key} | {doc[key]['p50_ms']:.3f} | {doc[key]['p99_ms']:.3f} |")
    lines += ["", "Budget: 0.3 ms per step at batch 1; model under 5 MB.", ""]
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
