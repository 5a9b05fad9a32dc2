"""Lane following (the traffic map's kinematic prior) on the evaluation's judged samples.

For each rotation folder written by ``python -m training.evaluation.cross_region`` (default
``var/rotations``: leave-one-region-out and the New York week split in time), this builds the
traffic map from the rotation dataset's training points, forecasts every judged sample (the
API-replay samples every method is scored on) with :meth:`TrafficMap.follow_lanes` from

* the last hour's displacement (``lane following (last hour)``: constant velocity's speed), and
* the current velocity (``lane following (current velocity)``: dead reckoning's, from the fixes
  of the last 15 minutes or a plausible reported SOG/COG,
  :func:`service.core.priors.current_velocity`),

and sets their RMSE per horizon beside the methods whose forecasts the rotation folder holds
(``forecasts-<method>.npz``: constant velocity, dead reckoning, stay-put, the prior gate, ...), as
the ratio to the best of constant velocity, dead reckoning and stay-put.

    python benchmarks/bench_lane_prior_judged.py [--root var/rotations] \\
        [--out reports/traffic-map-judged]

Reads only the rotation folders (which the evaluation harness builds from the bundled tracktable
files); writes ``OUT.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.core.geodesy import from_local_km, haversine_km, knots_to_km_per_h, to_local_km
from service.core.priors import current_velocity
from training.data.dataset import load_dataset
from training.data.traffic import build_traffic_map
from training.evaluation import cross_region

PRIOR_METHODS = ("constant-velocity", "dead-reckoning--current-velocity", "stay-put")


def load_judged(path: Path) -> Any:
    """The harness's judged-samples cache (pickled from ``__main__`` by the harness)."""
    main = sys.modules["__main__"]
    for name in ("Judged", "RotationSplit"):
        if hasattr(cross_region, name) and not hasattr(main, name):
            setattr(main, name, getattr(cross_region, name))
    with path.open("rb") as fh:
        return pickle.load(fh)  # the harness's own cache file


def rmse(pred_lat: npt.NDArray[Any], pred_lon: npt.NDArray[Any], samples: Any) -> list[float]:
    err = haversine_km(pred_lat, pred_lon, samples.true_lat, samples.true_lon)
    err = np.where(np.isfinite(samples.true_lat), err, np.nan)
    return [float(np.sqrt(np.nanmean(err[:, k] ** 2))) for k in range(err.shape[1])]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("var/rotations"))
    parser.add_argument("--out", type=Path, default=Path("reports/traffic-map-judged"))
    args = parser.parse_args()
    result: dict[str, Any] = {
        "command": f"python benchmarks/bench_lane_prior_judged.py --root {args.root} "
        f"--out {args.out}",
        "rotations": {},
    }
    for folder in sorted(p for p in args.root.iterdir() if (p / "judged.pkl").is_file()):
        samples = load_judged(folder / "judged.pkl").samples
        tmap = build_traffic_map(load_dataset(folder / "dataset").points)
        lat0, lon0 = samples.hist_lat[:, -1], samples.hist_lon[:, -1]
        steps = samples.true_lat.shape[1]
        rows: dict[str, list[float]] = {}
        for name in sorted(
            f.stem.removeprefix("forecasts-") for f in folder.glob("forecasts-*.npz")
        ):
            with np.load(folder / f"forecasts-{name}.npz") as f:
                rows[name] = rmse(f["lat"][:, :steps], f["lon"][:, :steps], samples)
        # Last hour's displacement as km/h (the local frame at the origin).
        e, n = to_local_km(lat0, lon0, samples.hist_lat[:, -1], samples.hist_lon[:, -1])
        e0, n0 = to_local_km(lat0, lon0, samples.hist_lat[:, -2], samples.hist_lon[:, -2])
        velocities = {"lane following (last hour)": np.stack([e - e0, n - n0], axis=1)}
        if samples.lead_lat is not None and samples.lead_lon is not None:
            speed_kn, course_deg = current_velocity(
                lat0,
                lon0,
                samples.lead_lat[:, 0],
                samples.lead_lon[:, 0],
                samples.sog_kn,
                samples.cog_deg,
            )
            kmh = knots_to_km_per_h(np.nan_to_num(speed_kn))
            c = np.radians(np.nan_to_num(course_deg))
            velocities["lane following (current velocity)"] = np.stack(
                [kmh * np.sin(c), kmh * np.cos(c)], axis=1
            )
        for name, vel in velocities.items():
            moves = tmap.follow_lanes(lat0, lon0, np.nan_to_num(vel), steps=steps)
            plat, plon = from_local_km(lat0[:, None], lon0[:, None], moves[..., 0], moves[..., 1])
            rows[name] = rmse(plat, plon, samples)
        best = np.min([rows[m] for m in PRIOR_METHODS if m in rows], axis=0)
        result["rotations"][folder.name] = {
            "samples": len(samples),
            "origin_in_map": float(tmap.covers(lat0, lon0).mean()),
            "rmse_km": rows,
            "ratio_to_best_prior": {
                k: (np.asarray(v) / best).round(3).tolist() for k, v in rows.items()
            },
        }
        print(
            f"\n{folder.name}: {len(samples)} samples, "
            f"{result['rotations'][folder.name]['origin_in_map']:.0%} of origins in the map"
        )
        for k, v in rows.items():
            ratio = " / ".join(f"{x:.2f}" for x in np.asarray(v) / best)
            print(f"  {k:40s} {' / '.join(f'{x:6.2f}' for x in v)}   x best prior {ratio}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
