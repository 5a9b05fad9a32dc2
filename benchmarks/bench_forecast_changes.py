"""Which judged forecasts a design change made worse: two cross-region roots, forecast by forecast.

    python benchmarks/bench_forecast_changes.py --before var/rot --after var/rotcb \\
        --rotations time-NYHarbor_2020_12_first_week --seeds 0,3,6 --horizon-h 3 \\
        --out reports/centroid-prior/forecast-changes

Reads what ``python -m training.evaluation.cross_region --root ROOT`` wrote in each root: the
rotation's ``judged.pkl`` (from ``--before``; both roots must hold the same replay),
``forecasts-stay-put.npz`` and ``forecasts/cnn-ppo-seed-S.npz``. For each rotation and seed it
prints and writes (``OUT.{md,json}``) the change in the sum of squared errors at
``--horizon-h`` and the ``--top`` forecasts whose squared error grew most: the vessel (MMSI),
its error before, after and under stay-put. A mean RMSE hides whether a change comes from many
forecasts or from a few; this says which.
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core.geodesy import FloatArray, haversine_km  # noqa: E402
from training.evaluation.comparison import SampleSet  # noqa: E402
from training.evaluation.cross_region import Judged, load_judged  # noqa: E402


def errors_km(path: Path, samples: SampleSet) -> FloatArray:
    """``[S, H]`` haversine errors of the forecasts stored at ``path``."""
    f = np.load(path)
    return haversine_km(f["lat"], f["lon"], samples.true_lat, samples.true_lon)


@functools.cache
def _judged(path: Path) -> Judged:
    """A rotation's judged replay, read once for all its seeds."""
    return load_judged(path)


def changes(
    before: Path, after: Path, rotation: str, seed: int, horizon_h: int, top: int
) -> dict[str, Any]:
    """One rotation and seed: the change of the squared errors at ``horizon_h`` and the
    forecasts that grew most."""
    judged = _judged(before / rotation / "judged.pkl")
    s = judged.samples
    k = horizon_h - 1
    stay = errors_km(before / rotation / "forecasts-stay-put.npz", s)[:, k]
    name = f"forecasts/cnn-ppo-seed-{seed}.npz"
    e0 = errors_km(before / rotation / name, s)[:, k]
    e1 = errors_km(after / rotation / name, s)[:, k]
    grew = e1**2 - e0**2
    order = np.argsort(-grew)[:top]
    return {
        "rotation": rotation,
        "seed": seed,
        "n": len(s),
        "sum_sq_before_km2": float((e0**2).sum()),
        "sum_sq_change_km2": float(grew.sum()),
        "rmse_before_km": float(np.sqrt(np.mean(e0**2))),
        "rmse_after_km": float(np.sqrt(np.mean(e1**2))),
        "top": [
            {
                "forecast": int(i),
                "mmsi": int(judged.tracks[i].mmsi),
                "before_km": float(e0[i]),
                "after_km": float(e1[i]),
                "stay_put_km": float(stay[i]),
                "share_of_change": float(grew[i] / grew.sum()) if grew.sum() > 0 else None,
            }
            for i in order
        ],
    }


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report."""
    lines = [
        f"# Forecasts a change made worse, at {doc['horizon_h']} h",
        "",
        f"`{doc['command']}`: judged RMSE before / after per rotation and seed, the change of "
        "the sum of squared errors, and the forecasts whose squared error grew most (error "
        "km before / after / stay-put).",
        "",
        "| rotation | seed | forecasts | RMSE km before / after | change of sum of squares | "
        "forecasts that grew most: index (MMSI) before / after / stay-put km |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in doc["runs"]:
        tops = "; ".join(
            f"{t['forecast']} ({t['mmsi']}) {t['before_km']:.1f} / {t['after_km']:.1f} / "
            f"{t['stay_put_km']:.1f}"
            for t in r["top"]
        )
        lines.append(
            f"| {r['rotation']} | {r['seed']} | {r['n']} | {r['rmse_before_km']:.2f} / "
            f"{r['rmse_after_km']:.2f} | {r['sum_sq_change_km2']:+.0f} of "
            f"{r['sum_sq_before_km2']:.0f} km² | {tops} |"
        )
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="cross_region root")
    parser.add_argument("--after", type=Path, required=True, help="cross_region root")
    parser.add_argument("--rotations", required=True, help="comma-separated rotation folders")
    parser.add_argument("--seeds", default="0,3,6")
    parser.add_argument("--horizon-h", type=int, default=3, choices=(1, 2, 3, 4))
    parser.add_argument("--top", type=int, default=4)
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.json")
    args = parser.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",") if x]
    doc: dict[str, Any] = {
        "command": shlex.join(
            [
                "python",
                "benchmarks/bench_forecast_changes.py",
                *(sys.argv[1:] if argv is None else argv),
            ]
        ),
        "horizon_h": args.horizon_h,
        "runs": [
            changes(args.before, args.after, rot, seed, args.horizon_h, args.top)
            for rot in args.rotations.split(",")
            if rot
            for seed in seeds
        ],
    }
    for r in doc["runs"]:
        print(
            f"{r['rotation']} seed {r['seed']}: sum of squares {r['sum_sq_change_km2']:+.0f} of "
            f"{r['sum_sq_before_km2']:.0f} km^2; top "
            + ", ".join(f"{t['mmsi']} {t['before_km']:.1f}->{t['after_km']:.1f}" for t in r["top"])
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    write_markdown(doc, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
