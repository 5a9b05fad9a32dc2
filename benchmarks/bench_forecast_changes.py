"""Which judged forecasts a design change made worse: two cross-region roots, forecast by forecast.

    python benchmarks/bench_forecast_changes.py --before var/rot --after var/rotcb \\
        --rotations time-NYHarbor_2020_12_first_week --seeds 0,3,6 --horizon-h 3 \\
        --out reports/centroid-prior/forecast-changes

Reads what ``python -m training.evaluation.cross_region --root ROOT`` wrote in each root: the
rotation's ``judged.pkl`` (from ``--before``; both roots must hold the same replay),
``forecasts-stay-put.npz`` and ``forecasts/cnn-ppo-seed-S.npz``. For each rotation and seed it
prints and writes (``OUT.{md,json}``) the change in the sum of squared errors at
``--horizon-h`` and the ``--top`` forecasts whose squared error grew most: the vessel (MMSI),
its error before, after and under stay-put, and where it was: its distance from the origin
1-6 h before it, the truth's 1-4 h after, and the after design's forecast's. A mean RMSE hides
whether a change comes from many forecasts or from a few; this says which, and what those
vessels were doing.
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

#: Hours before the origin at which the report shows where the vessel was.
BACK_H = (6, 5, 4, 3, 2, 1)


def where_km(judged: Judged, index: int, lat: FloatArray, lon: FloatArray) -> list[float]:
    """Distances (km) from forecast ``index``'s origin of the positions ``lat``/``lon``."""
    track = judged.tracks[index]
    o_lat, o_lon = float(track.lat_deg[-1]), float(track.lon_deg[-1])
    return [float(d) for d in haversine_km(o_lat, o_lon, np.asarray(lat), np.asarray(lon))]


def history_km(judged: Judged, index: int) -> list[float]:
    """How far forecast ``index``'s vessel was from its origin :data:`BACK_H` hours before it
    (its track linearly interpolated)."""
    track = judged.tracks[index]
    t = np.asarray(track.t_s, np.float64)
    at = t[-1] - 3600.0 * np.asarray(BACK_H, np.float64)
    lat = np.interp(at, t, np.asarray(track.lat_deg, np.float64))
    lon = np.interp(at, t, np.asarray(track.lon_deg, np.float64))
    return where_km(judged, index, lat, lon)


def errors_km(forecasts: Any, samples: SampleSet) -> FloatArray:
    """``[S, H]`` haversine errors of ``forecasts`` (an ``.npz`` of ``lat``, ``lon`` [S, H])."""
    return haversine_km(forecasts["lat"], forecasts["lon"], samples.true_lat, samples.true_lon)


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
    stay = errors_km(np.load(before / rotation / "forecasts-stay-put.npz"), s)[:, k]
    name = f"forecasts/cnn-ppo-seed-{seed}.npz"
    f0, f1 = np.load(before / rotation / name), np.load(after / rotation / name)
    e0, e1 = errors_km(f0, s)[:, k], errors_km(f1, s)[:, k]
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
                "history_km_from_origin": history_km(judged, int(i)),
                "truth_km_from_origin": where_km(judged, int(i), s.true_lat[i], s.true_lon[i]),
                "before_km_from_origin": where_km(judged, int(i), f0["lat"][i], f0["lon"][i]),
                "after_km_from_origin": where_km(judged, int(i), f1["lat"][i], f1["lon"][i]),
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
    lines += [
        "",
        "## Where those vessels were and went",
        "",
        "Distance (km) from the forecast's origin of the vessel's track "
        + ", ".join(f"{h} h" for h in BACK_H)
        + " before the origin, of where it truly was 1 / 2 / 3 / 4 h after, and of the before "
        "and after designs' forecasts (that seed's ensembles).",
        "",
        "| rotation | seed | forecast (MMSI) | track "
        + " / ".join(f"-{h} h" for h in BACK_H)
        + " | truth +1 / +2 / +3 / +4 h | before's forecast | after's forecast |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in doc["runs"]:
        for t in r["top"]:
            if "history_km_from_origin" not in t:
                continue
            lines.append(
                f"| {r['rotation']} | {r['seed']} | {t['forecast']} ({t['mmsi']}) | "
                + " / ".join(f"{d:.1f}" for d in t["history_km_from_origin"])
                + " | "
                + " / ".join(f"{d:.1f}" for d in t["truth_km_from_origin"])
                + " | "
                + " / ".join(f"{d:.1f}" for d in t["before_km_from_origin"])
                + " | "
                + " / ".join(f"{d:.1f}" for d in t["after_km_from_origin"])
                + " |"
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
