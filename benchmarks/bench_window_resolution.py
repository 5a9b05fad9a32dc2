"""What the window store's slot length (``VTS_WINDOW_RESOLUTION_S``) costs in forecast accuracy.

The service keeps one fix per slot of each vessel's 10 h window so that a vessel fits in a few KiB
of Redis. This program replays the raw reports of the test voyages through the service's own window
store and forecasting (the DESIGN "judged" protocol, as ``vts evaluate`` runs it) once per slot
length, and prints and writes the API's RMSE per horizon against the cleaned track:

    python benchmarks/bench_window_resolution.py [--data var/dataset] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.config import Settings
from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import haversine_km
from service.predictor import OnnxPolicy
from service.resources import window_policy
from training.data.dataset import load_dataset
from training.data.readers import tracktable_sources
from training.evaluation.replay import replay_samples

RESOLUTIONS_S = (1, 60, 300, 600)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--model", type=Path, default=Settings().model_path)
    parser.add_argument("--out", type=Path, default=Path("reports/window-resolution"))
    args = parser.parse_args()

    dataset = load_dataset(args.data)
    policy = OnnxPolicy(args.model)
    files = tracktable_sources()
    rows = []
    for resolution_s in RESOLUTIONS_S:
        t0 = time.perf_counter()
        window = window_policy(Settings(window_resolution_s=resolution_s))
        replay = replay_samples(dataset.voyages, files, api_policy=policy, window=window)
        assert replay.api_lat is not None and replay.api_lon is not None
        s = replay.samples
        err = haversine_km(replay.api_lat, replay.api_lon, s.true_lat, s.true_lon)
        rmse = np.sqrt(np.mean(err**2, axis=0))
        methods = replay.stats.api_methods
        rows.append(
            {
                "resolution_s": resolution_s,
                "samples": int(err.shape[0]),
                "rmse_km": [round(float(x), 4) for x in rmse],
                "mean_km": [round(float(x), 4) for x in err.mean(axis=0)],
                "methods": methods,
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
        print(
            f"resolution {resolution_s:>4} s: {err.shape[0]} forecasts, RMSE km "
            + " / ".join(f"{x:.3f}" for x in rmse)
            + f", methods {methods}",
            flush=True,
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(
        json.dumps({"model": policy.version, "rows": rows}, indent=2) + "\n"
    )
    header = " | ".join(f"{h} h" for h in range(1, MAX_HORIZON_H + 1))
    lines = [
        "# Window slot length against forecast accuracy",
        "",
        f"Command: `python benchmarks/bench_window_resolution.py --data {args.data}`. Model "
        f"`{policy.version}`. The raw reports of the test voyages replayed through the service's "
        "window store and forecasting (DESIGN's judged protocol, as in `vts evaluate`), once per "
        "slot length; RMSE of the API's answers against the cleaned track, km.",
        "",
        f"| slot length (s) | forecasts | {header} | methods |",
        "| --- | --- | " + " | ".join("---" for _ in range(MAX_HORIZON_H)) + " | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['resolution_s']} | {r['samples']} | "
            + " | ".join(f"{x:.3f}" for x in r["rmse_km"])
            + f" | {r['methods']} |"
        )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out.with_suffix('.md')} and .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
