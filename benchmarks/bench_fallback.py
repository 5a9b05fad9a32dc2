"""The short-history fallback (constant velocity, or stay-put where the vessel's own back-test says
so) against plain constant velocity, on the judged replays of the cross-region rotations.

    python benchmarks/bench_fallback.py --root var/m2/rot-final [--out reports/fallback]

A vessel with under the model's 10 h of track gets a kinematic fallback
(:mod:`service.forecasting`); since the change it is stay-put instead of constant velocity where
:func:`service.core.kinematics.stay_put_backtests_better` says stay-put has been closer over the
vessel's last 1-3 h. Too few judged forecasts have short histories to score that directly, so
every judged forecast of each rotation (``ROOT/<rotation>/judged.pkl``, written by
:mod:`training.evaluation.cross_region`) is replayed as if only its last ``h`` hours were known
(h = 1, 2, 3, 5, 9) and the fallback's RMSE is set against constant velocity's and stay-put's
from the same origins and truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.geodesy import haversine_km  # noqa: E402
from service.core.kinematics import (  # noqa: E402
    constant_velocity,
    stay_put,
    stay_put_backtests_better,
)
from training.evaluation.cross_region import load_judged  # noqa: E402

HISTORIES_H = (1, 2, 3, 5, 9)


def main() -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, required=True, help="cross-region harness root")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "fallback")
    args = parser.parse_args()
    doc: dict[str, dict[str, object]] = {}
    lines = [
        "# The short-history fallback on the judged replays",
        "",
        f"`python benchmarks/bench_fallback.py --root {args.root}`: every judged forecast of "
        "each rotation as if only its last h hours were known. RMSE of the fallback (constant "
        "velocity, or stay-put where the vessel's own last 1-3 h say so) / RMSE of constant "
        "velocity, and / the better of constant velocity and stay-put, at 1 / 2 / 3 / 4 h.",
        "",
        "| rotation | forecasts | h | fallback / constant velocity | fallback / best of CV, "
        "stay-put | stay-put chosen |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for rot in sorted(p for p in args.root.iterdir() if (p / "judged.pkl").is_file()):
        s = load_judged(rot / "judged.pkl").samples
        lat, lon = np.asarray(s.hist_lat, np.float64), np.asarray(s.hist_lon, np.float64)
        t_lat, t_lon = np.asarray(s.true_lat), np.asarray(s.true_lon)

        def rmse(
            f_lat: np.ndarray,
            f_lon: np.ndarray,
            t_lat: np.ndarray = t_lat,
            t_lon: np.ndarray = t_lon,
        ) -> np.ndarray:
            return np.sqrt(np.nanmean(haversine_km(f_lat, f_lon, t_lat, t_lon) ** 2, axis=0))

        cv_lat, cv_lon = constant_velocity(lat, lon, 4)
        sp_lat, sp_lon = stay_put(lat[:, -1], lon[:, -1], 4)
        cv, sp = rmse(cv_lat, cv_lon), rmse(sp_lat, sp_lon)
        rows = {}
        for h in HISTORIES_H:
            rest = stay_put_backtests_better(lat, lon, np.full(len(lat), h))
            f_lat, f_lon = cv_lat.copy(), cv_lon.copy()
            f_lat[rest], f_lon[rest] = sp_lat[rest], sp_lon[rest]
            got = rmse(f_lat, f_lon)
            rows[str(h)] = {
                "over_cv": (got / cv).tolist(),
                "over_best": (got / np.minimum(cv, sp)).tolist(),
                "stay_put_share": float(rest.mean()),
            }
            lines.append(
                f"| {rot.name} | {len(lat)} | {h} | "
                + " / ".join(f"{x:.2f}" for x in got / cv)
                + " | "
                + " / ".join(f"{x:.2f}" for x in got / np.minimum(cv, sp))
                + f" | {rest.mean():.0%} |"
            )
        doc[rot.name] = {"forecasts": len(lat), "cv_rmse_km": cv.tolist(), "by_history_h": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
