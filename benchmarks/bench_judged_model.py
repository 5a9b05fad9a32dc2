"""The served model on the judged protocol (DESIGN "How forecasts are judged"), offline.

    python benchmarks/bench_judged_model.py [--data var/dataset] [--model models/cnn_ppo_actor.onnx]
        [--split test] [--out reports/judged-model]

The raw tracktable reports of the dataset's ``--split`` voyages are replayed into the service's
window store (:func:`training.evaluation.replay.replay_samples`); at every hourly origin with
10 h behind and 4 h ahead of continuous track, the model forecasts through
:func:`service.forecasting.forecast_tracks` (what the API answers) and the three kinematic
baselines forecast from the same stored window through the same rollout: constant velocity (the
last hour), dead reckoning (current velocity: SOG/COG where reported, else the fixes' 15 minutes),
stay-put. Writes RMSE per horizon and the ratio to the best baseline.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.features import build_features  # noqa: E402
from service.core.geodesy import haversine_km  # noqa: E402
from service.core.rollout import rollout_state  # noqa: E402
from service.core.state import fine_track, state_vector  # noqa: E402
from service.forecasting import forecast_tracks  # noqa: E402
from service.predictor import OnnxPolicy  # noqa: E402
from service.window_store import Track  # noqa: E402
from training.data.readers import tracktable_sources  # noqa: E402
from training.evaluation.replay import replay_samples  # noqa: E402
from training.provenance import code_revision  # noqa: E402

BASELINES = ("constant_velocity", "dead_reckoning", "stay_put")


def baseline_forecasts(
    tracks: list[Track], policy: OnnxPolicy
) -> dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
    """Each prior alone, rolled out from the same stored windows as the model."""
    config = policy.feature_config
    fine = [fine_track(t.t_s, t.lat_deg, t.lon_deg) for t in tracks]
    lat = np.stack([f[0] for f in fine])
    lon = np.stack([f[1] for f in fine])
    hist_lat, hist_lon = lat[:, ::12], lon[:, ::12]
    heading = build_features(hist_lat, hist_lon, config).heading
    sog = np.array([t.sog_kn[-1] for t in tracks])
    cog = np.array([t.cog_deg[-1] for t in tracks])
    state = state_vector(lat, lon, sog, cog, heading)
    out = {}
    for k, name in enumerate(BASELINES):

        def pick(maps: np.ndarray, st: np.ndarray, priors: np.ndarray, k: int = k) -> np.ndarray:
            return np.asarray(priors[:, k, :])

        out[name] = rollout_state(hist_lat, hist_lon, state, pick, config, 4)
    return out


def rmse(lat: np.ndarray, lon: np.ndarray, t_lat: np.ndarray, t_lon: np.ndarray) -> list[float]:
    d = haversine_km(lat, lon, t_lat, t_lon)
    return [float(np.sqrt(np.nanmean(d[:, k] ** 2))) for k in range(d.shape[1])]


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--model", type=Path, default=REPO / "models" / "cnn_ppo_actor.onnx")
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "judged-model")
    parser.add_argument(
        "--report-interval-s",
        type=int,
        default=0,
        help="replay one raw report per this many seconds (0: every report)",
    )
    parser.add_argument(
        "--emulate-sog",
        nargs="?",
        const="chord",
        default=None,
        choices=("chord", "track"),
        help="give every replayed report a SOG/COG: its chord from the previous one (chord, "
        "the default of the flag) or the cleaned track's central difference over 2 minutes "
        "(track, closer to a GPS's)",
    )
    args = parser.parse_args()
    policy = OnnxPolicy(args.model, threads=1)
    voyages = pl.read_parquet(args.data / "voyages.parquet")
    files = tracktable_sources()
    rep = replay_samples(
        voyages,
        files,
        split=args.split,
        keep_tracks=True,
        report_interval_s=args.report_interval_s,
        emulate_sog=args.emulate_sog or False,
    )
    tracks = rep.tracks or []
    s = rep.samples
    answers = forecast_tracks(tracks=tracks, policy=policy)
    m_lat = np.array([[p.lat_deg for p in a.points] for a in answers])
    m_lon = np.array([[p.lon_deg for p in a.points] for a in answers])
    methods: dict[str, int] = {}
    for a in answers:
        methods[str(a.method)] = methods.get(str(a.method), 0) + 1
    full = [i for i, a in enumerate(answers) if str(a.method) == "cnn-ppo"]
    rows = {"cnn_ppo (API)": rmse(m_lat, m_lon, s.true_lat, s.true_lon)}
    for name, (lat, lon) in baseline_forecasts([tracks[i] for i in full], policy).items():
        b_lat, b_lon = m_lat.copy(), m_lon.copy()
        b_lat[full], b_lon[full] = lat, lon
        rows[name] = rmse(b_lat[full], b_lon[full], s.true_lat[full], s.true_lon[full])
    rows["cnn_ppo (API)"] = rmse(m_lat[full], m_lon[full], s.true_lat[full], s.true_lon[full])
    radius = np.array([[p.radius90_km for p in a.points] for a in answers])
    err = haversine_km(m_lat, m_lon, s.true_lat, s.true_lon)
    inside = (err <= radius) & np.isfinite(err)
    coverage = [float(inside[:, k][np.isfinite(err[:, k])].mean()) for k in range(err.shape[1])]
    best = np.min([rows[n] for n in BASELINES], axis=0)
    ratio = [float(x) for x in np.asarray(rows["cnn_ppo (API)"]) / best]
    doc = {
        "command": "python benchmarks/bench_judged_model.py " + " ".join(sys.argv[1:]),
        "code_revision": code_revision(),
        "model": str(args.model),
        "version": policy.version,
        "data": str(args.data),
        "split": args.split,
        "report_interval_s": args.report_interval_s,
        "emulate_sog": args.emulate_sog,
        "raw_reports_replayed": rep.stats.raw_reports,
        "samples": len(full),
        "api_methods": methods,
        "rmse_km": rows,
        "ratio_to_best_baseline": ratio,
        "radius90_coverage_all_answers": coverage,
        "radius90_mean_km": [float(np.nanmean(radius[:, k])) for k in range(radius.shape[1])],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [
        "# Served model on the judged replay",
        "",
        f"`{doc['command']}`; model {policy.version}; {len(full)} forecasts of the model "
        f"(API methods {methods}); split `{args.split}` of {args.data}; "
        + (
            f"one raw report per {args.report_interval_s} s replayed "
            if args.report_interval_s
            else "every raw report replayed "
        )
        + f"({rep.stats.raw_reports})"
        + (
            {
                None: ".",
                "chord": "; SOG/COG emulated from the chord to the previous report.",
                "track": "; SOG/COG emulated from the cleaned track's central difference over "
                "2 minutes.",
            }[args.emulate_sog]
        ),
        "",
        "| method | 1 h | 2 h | 3 h | 4 h |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, vals in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    lines.append("| CNN-PPO / best baseline | " + " | ".join(f"{v:.3f}" for v in ratio) + " |")
    lines.append(
        "| radius90_km coverage (every API answer) | "
        + " | ".join(f"{100 * v:.1f} %" for v in coverage)
        + " |"
    )
    lines.append("")
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
