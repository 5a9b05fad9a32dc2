"""Coverage of ``radius90_km`` on every leave-one-region-out rotation (reports/calibration.*).

    python -m training.evaluation.calibration_report --data var/dataset --out reports/calibration

For each tracktable source file S (the rotation "hold S out"):

1. the model: the rotation's own model ``ROTATIONS/holdout-S/model-s0/cnn_ppo_actor.onnx`` (from
   ``training.evaluation.cross_region``, trained without S) when it exists, else the shipped
   model (then only the table is held out);
2. the table: the rotation model's sidecar table when it has one (``vts export`` fits it on that
   run's validation voyages), else :func:`training.evaluation.calibration.calibrate` through the
   service's own forecasting on the validation windows ``vts train --holdout-source S`` would
   hold out (voyages of the other two files only), for the model and the kinematic fallbacks;
3. the test: the judged replay (:func:`training.evaluation.replay.replay_samples`) of every voyage
   of S: raw reports through the service's window store, the API's forecast
   (:func:`service.forecasting.forecast_tracks` with that table: the model, or the fallback the
   service picks by history) at every hourly origin with 10 h behind and 4 h ahead of continuous
   track, each point compared with the cleaned track at its time.

Reported per rotation and horizon: coverage (share of true positions within ``radius90_km``) of
the forecasts as served, the mean radius, and the same for constant velocity and stay-put
forecast on every sample (the fallbacks' own tables). The bar is 85-95 % at every horizon. With the
shipped model, only the table is held out (the model saw the training voyages of all three
files); the report says which model each rotation used.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import haversine_km
from service.core.kinematics import constant_velocity, stay_put
from service.core.model_card import ModelCard, sidecar_path
from service.core.uncertainty import RadiusCalibration, radius90_km, situation_of
from service.forecasting import forecast_tracks, speed_hint_kn
from service.predictor import OnnxPolicy
from training.evaluation.calibration import calibrate, service_forecaster, validation_windows
from training.provenance import code_revision

#: The coverage bar of the issue, per horizon.
BAR = (0.85, 0.95)
#: Verified points of a horizon a deployment needs before it rescales its radii (simulation).
LIVE_MIN_N = 50


def _coverage(errors: np.ndarray, radius: np.ndarray) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"coverage": [], "mean_radius_km": [], "rmse_km": [], "n": []}
    for k in range(errors.shape[1]):
        ok = np.isfinite(errors[:, k])
        e, r = errors[ok, k], radius[ok, k]
        out["coverage"].append(float(np.mean(e <= r)) if e.size else float("nan"))
        out["mean_radius_km"].append(float(np.mean(r)) if e.size else float("nan"))
        out["rmse_km"].append(float(np.sqrt(np.mean(e**2))) if e.size else float("nan"))
        out["n"].append(int(e.size))
    return out


def rotation_report(
    data: Path, source: str, *, shipped: Path, rotations: Path, preset: str
) -> dict[str, Any]:
    """Coverage of one rotation (hold ``source`` out); see the module docstring."""
    from training.data.dataset import load_dataset

    e_model = rotations / f"holdout-{source}" / "model-s0" / "cnn_ppo_actor.onnx"
    held_out_model = e_model.is_file()
    model_path = e_model if held_out_model else shipped
    policy = OnnxPolicy(model_path)
    table: RadiusCalibration | None = ModelCard.load(sidecar_path(model_path)).calibration
    fitted_here = not held_out_model or table is None
    if fitted_here:
        windows = validation_windows(data, preset, holdout_source=source)
        table = calibrate(
            service_forecaster(policy, points=load_dataset(data).points),
            windows,
            source={"holdout": source},
        )
    ds = load_dataset(data)
    voyages = ds.voyages.with_columns(
        pl.when(pl.col("source") == source)
        .then(pl.lit("test"))
        .otherwise(pl.lit("train"))
        .alias("split")
    )
    lo, hi = BAR
    judged = judged_coverage(voyages, policy, table)
    return {
        "model": str(model_path),
        "model_version": policy.version,
        "model_held_out": held_out_model,
        "table": {
            "fitted_here": fitted_here,
            "windows": table.source.get("windows"),
            "methods": {m: t.n for m, t in table.methods.items()},
        },
        **judged,
        "served_meets_bar": [lo <= c <= hi for c in judged["served"]["coverage"]],
    }


def local_report(
    data: Path, source: str, *, shipped: Path, fraction: float = 0.5
) -> dict[str, Any]:
    """A centre recalibrating on its own waters: the table fitted on every window of the
    earliest ``fraction`` of ``source``'s voyages (by start time), tested on the judged replay
    of the rest."""
    from training.data.dataset import load_dataset, make_windows

    ds = load_dataset(data)
    own = ds.voyages.filter(pl.col("source") == source).sort("start_s")
    n_cal = max(1, round(fraction * own.height))
    cal_ids = own.get_column("voyage_idx").head(n_cal).to_list()
    test_ids = own.get_column("voyage_idx").tail(own.height - n_cal).to_list()
    policy = OnnxPolicy(shipped)
    windows = make_windows(ds.points.filter(pl.col("voyage_idx").is_in(cal_ids)))
    table = calibrate(
        service_forecaster(policy, points=ds.points), windows, source={"local": source}
    )
    voyages = ds.voyages.with_columns(
        pl.when(pl.col("voyage_idx").is_in(test_ids))
        .then(pl.lit("test"))
        .otherwise(pl.lit("train"))
        .alias("split")
    )
    lo, hi = BAR
    judged = judged_coverage(voyages, policy, table)
    return {
        "calibration_voyages": n_cal,
        "calibration_windows": len(windows),
        "test_voyages": len(test_ids),
        **judged,
        "served_meets_bar": [lo <= c <= hi for c in judged["served"]["coverage"]],
    }


def live_scale(
    errors: np.ndarray,
    radius: np.ndarray,
    origin_t_s: np.ndarray,
    groups: np.ndarray,
    *,
    min_n: int = LIVE_MIN_N,
    coverage: float = 0.9,
) -> np.ndarray:
    """``[S, H]`` multipliers of the radius a deployment could learn from its own verification:
    for each forecast, the conformal quantile of error / radius over the points of the same
    horizon and group (``groups``: stopped or moving) that had come true before its origin,
    once there are ``min_n``; 1 before that. A simulation of recalibrating on live scores in
    time order; the service does not do this (yet)."""
    from training.evaluation.calibration import conformal_quantile

    scale = np.ones_like(radius)
    order = np.argsort(origin_t_s, kind="stable")
    for k in range(radius.shape[1]):
        due = origin_t_s + 3600.0 * (k + 1)
        ratio = errors[:, k] / radius[:, k]
        for i in order:
            known = np.isfinite(ratio) & (due <= origin_t_s[i]) & (groups == groups[i])
            if int(known.sum()) >= min_n:
                q = conformal_quantile(ratio[known], coverage)
                scale[i, k] = q if q is not None else 1.0
    return scale


def judged_coverage(
    voyages: pl.DataFrame, policy: OnnxPolicy, table: RadiusCalibration
) -> dict[str, Any]:
    """Coverage of ``table``'s radii on the judged replay of the ``test`` voyages: as served, by
    served method, and the fallbacks' tables on every sample."""
    from training.data.readers import tracktable_paths
    from training.evaluation.replay import replay_samples

    files = {p.stem: p for p in tracktable_paths()}
    rep = replay_samples(voyages, files, split="test", keep_tracks=True)
    tracks = rep.tracks or []
    s = rep.samples
    answers = forecast_tracks(tracks=tracks, policy=policy, calibration=table)
    lat = np.array([[p.lat_deg for p in a.points] for a in answers]).reshape(-1, MAX_HORIZON_H)
    lon = np.array([[p.lon_deg for p in a.points] for a in answers]).reshape(-1, MAX_HORIZON_H)
    radius = np.array([[p.radius90_km for p in a.points] for a in answers]).reshape(
        -1, MAX_HORIZON_H
    )
    methods = np.array([a.method.value for a in answers])
    errors = haversine_km(lat, lon, s.true_lat, s.true_lon)
    served = _coverage(errors, radius)
    by_method = {
        str(m): {
            "samples": int(np.sum(methods == m)),
            **_coverage(errors[methods == m], radius[methods == m]),
        }
        for m in np.unique(methods)
    }
    # The fallbacks' own tables on every sample (same histories, same situations).
    history_h = np.array([a.history_h for a in answers])
    sog = np.array([speed_hint_kn(t) for t in tracks])
    situation = situation_of(s.hist_lat, s.hist_lon, history_h, sog)
    o_lat, o_lon = s.hist_lat[:, -1], s.hist_lon[:, -1]
    fallbacks = {}
    for name, (f_lat, f_lon) in {
        "constant-velocity": constant_velocity(s.hist_lat, s.hist_lon, MAX_HORIZON_H),
        "stay-put": stay_put(o_lat, o_lon, MAX_HORIZON_H),
    }.items():
        r = radius90_km(table, name, situation, f_lat, f_lon, o_lat, o_lon)
        fallbacks[name] = _coverage(haversine_km(f_lat, f_lon, s.true_lat, s.true_lon), r)
    stopped = situation.speed_km_h < 1.0
    online = _coverage(errors, radius * live_scale(errors, radius, rep.origin_t_s, stopped))
    by_motion = {}
    for label, mask in (("stopped (< 1 km/h)", stopped), ("moving", ~stopped)):
        c = _coverage(errors[mask], radius[mask])
        c["p90_error_km"] = [
            float(np.nanpercentile(errors[mask, k], 90)) if mask.any() else float("nan")
            for k in range(MAX_HORIZON_H)
        ]
        by_motion[label] = c
    return {
        "samples": len(answers),
        "served": served,
        "live_rescaled": online,
        "by_motion": by_motion,
        "by_method": by_method,
        "fallback_tables": fallbacks,
        "replay": rep.stats.to_dict(),
    }


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report as Markdown."""

    def row(values: list[float], pct: bool) -> str:
        return " / ".join(f"{100 * v:.1f} %" if pct else f"{v:.2f}" for v in values)

    lines = [
        "# Calibration of radius90_km: coverage on every leave-one-region-out rotation",
        "",
        f"Command: `{doc['command']}` (code {doc['code_revision'][:12]}). For each tracktable "
        "file held out: the radius table is fitted (split-conformal, finite-sample rank, per "
        "method x horizon x speed x constant-velocity back-test cell) on the validation voyages "
        "of the other two files through the service's own forecasting; the test is the judged "
        "replay of every voyage of the held-out file through the service's window store, with "
        "the API's forecast (model or fallback, as served) at each hourly origin. Coverage = share "
        "of true positions within radius90_km, at 1 / 2 / 3 / 4 h. Bar: 85-95 % at every "
        "horizon. Models: each rotation's own CNN-PPO trained without the held-out file "
        "(`python -m training.evaluation.cross_region`, in the `--rotations` folder), or the "
        "shipped model where a rotation has none (then only the table is held out).",
        "",
        "| held out | model | samples | coverage as served | mean radius km | RMSE km | bar |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for source, r in doc["rotations"].items():
        model = (
            f"rotation model {r['model_version']}"
            if r["model_held_out"]
            else "shipped (table held out only)"
        )
        met = "met" if all(r["served_meets_bar"]) else "**missed**"
        sv = r["served"]
        lines.append(
            f"| {source} | {model} | {r['samples']} | {row(sv['coverage'], True)} | "
            f"{row(sv['mean_radius_km'], False)} | {row(sv['rmse_km'], False)} | {met} |"
        )
    lines += [
        "",
        "## By served method, and the fallbacks' tables on every sample",
        "",
        "| held out | method | samples | coverage | mean radius km |",
        "| --- | --- | --- | --- | --- |",
    ]
    for source, r in doc["rotations"].items():
        for m, c in r["by_method"].items():
            lines.append(
                f"| {source} | {m} (served) | {c['samples']} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} |"
            )
        for m, c in r["fallback_tables"].items():
            lines.append(
                f"| {source} | {m} (every sample) | {c['n'][0]} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} |"
            )
    r = doc["in_region"]
    sv = r["served"]
    lines += [
        "",
        "## In region, for comparison",
        "",
        "The shipped model with its sidecar's table (fitted on its validation voyages), judged "
        "replay of the test voyages of all three files (the split vts evaluate scores): "
        f"{r['samples']} forecasts, coverage as served {row(sv['coverage'], True)}, mean radius "
        f"{row(sv['mean_radius_km'], False)} km, RMSE {row(sv['rmse_km'], False)} km.",
    ]
    lines += [
        "",
        "## Simulation: radii rescaled from the deployment's own verification (not served)",
        "",
        "What live recalibration could add (a follow-up; the service does not do it): in time "
        "order, each forecast's radius times the conformal quantile of error / radius over the "
        f"points of its horizon and motion group (stopped or moving) that had already come true "
        f"in the same test, once there are {LIVE_MIN_N}. Two variants were tried on these same "
        "tests (one scale per horizon pooled over motion, and this one per motion group), so "
        "the table is not an untouched estimate.",
        "",
        "| test | coverage | mean radius km | bar |",
        "| --- | --- | --- | --- |",
    ]
    rows_live = [("in region", doc["in_region"])] + [
        (f"{source} held out", r) for source, r in doc["rotations"].items()
    ]
    for label, r in rows_live:
        c = r["live_rescaled"]
        met = "met" if all(BAR[0] <= x <= BAR[1] for x in c["coverage"]) else "**missed**"
        lines.append(
            f"| {label} | {row(c['coverage'], True)} | {row(c['mean_radius_km'], False)} | {met} |"
        )
    lines += [
        "",
        "## Stopped and moving vessels (as served)",
        "",
        "| held out | vessels | samples | coverage | mean radius km | 90th percentile error km |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for source, r in doc["rotations"].items():
        for label, c in r["by_motion"].items():
            lines.append(
                f"| {source} | {label} | {c['n'][0]} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} | {row(c['p90_error_km'], False)} |"
            )
    lines += [
        "",
        "## Recalibrated on the region's own earlier voyages",
        "",
        "What a centre does with its own data (`python -m training.evaluation.calibration "
        "--data <its prepared dataset>`): the table fitted on every window of the earliest half "
        "of the file's voyages (by start time), the judged replay of the later half as the test. "
        "The shipped model saw the training-split voyages of all files, so for it only the time "
        "order is held out.",
        "",
        "| region | calibration voyages / windows | test voyages | samples | coverage as served | "
        "mean radius km | bar |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for source, r in doc["local"].items():
        met = "met" if all(r["served_meets_bar"]) else "**missed**"
        lines.append(
            f"| {source} | {r['calibration_voyages']} / {r['calibration_windows']} | "
            f"{r['test_voyages']} | {r['samples']} | {row(r['served']['coverage'], True)} | "
            f"{row(r['served']['mean_radius_km'], False)} | {met} |"
        )
    misses = [
        f"{source} at {k + 1} h ({100 * r['served']['coverage'][k]:.1f} %)"
        for source, r in doc["rotations"].items()
        for k, ok in enumerate(r["served_meets_bar"])
        if not ok
    ]
    local_misses = [
        f"{source} at {k + 1} h ({100 * r['served']['coverage'][k]:.1f} %)"
        for source, r in doc["local"].items()
        for k, ok in enumerate(r["served_meets_bar"])
        if not ok
    ]
    in_region = doc["in_region"]["served"]["coverage"]
    lines += [
        "",
        "## Verdict",
        "",
        "Leave-one-region-out: bar met at every horizon of every rotation."
        if not misses
        else "Leave-one-region-out: bar **missed** at " + "; ".join(misses) + ". A table "
        "fitted on two regions does not carry its coverage to the third: the error of a forecast "
        "in the same situation (speed, back-test) differs between these waters (see the table "
        "of stopped and moving vessels: where the held-out region's 90th-percentile error is "
        "above the radius fitted on the other two, it is under-covered, and over-covered where "
        "it is below).",
        "",
        "Recalibrated locally: "
        + (
            "bar met everywhere."
            if not local_misses
            else "bar **missed** at " + "; ".join(local_misses) + ": the later voyages of a "
            "file are not exchangeable with its earlier ones either (different vessels and "
            "days), and where the test holds few voyages or forecasts (see the table) a few "
            "voyages move the coverage by tens of points."
        ),
        "",
        "In region (test voyages of all three files, the table from the validation voyages): "
        + " / ".join(f"{100 * c:.1f} %" for c in in_region)
        + (
            " - within the bar."
            if all(BAR[0] <= c <= BAR[1] for c in in_region)
            else " - the bar is missed where below 85 %."
        ),
        "",
    ]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """Write ``OUT.json`` and ``OUT.md`` (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--model", type=Path, default=Path("models/cnn_ppo_actor.onnx"))
    parser.add_argument("--rotations", type=Path, default=Path("var/rotations"))
    parser.add_argument("--preset", default="full")
    parser.add_argument("--out", type=Path, default=Path("reports/calibration"))
    args = parser.parse_args(argv)
    from training.data.dataset import load_dataset

    sources = sorted(load_dataset(args.data).voyages.get_column("source").unique().to_list())
    doc: dict[str, Any] = {
        "command": "python -m training.evaluation.calibration_report "
        f"--data {args.data} --model {args.model} --rotations {args.rotations} --out {args.out}",
        "code_revision": code_revision() or "unknown",
        "bar": list(BAR),
        "rotations": {},
    }
    policy = OnnxPolicy(args.model)
    shipped = ModelCard.load(sidecar_path(args.model)).calibration
    assert shipped is not None, "calibrate first: python -m training.evaluation.calibration"
    doc["in_region"] = judged_coverage(load_dataset(args.data).voyages, policy, shipped)
    cov = doc["in_region"]["served"]["coverage"]
    print("in region (test voyages): " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    doc["local"] = {}
    for source in sources:
        doc["local"][source] = local_report(args.data, source, shipped=args.model)
        cov = doc["local"][source]["served"]["coverage"]
        print(f"{source} recalibrated locally: " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    for source in sources:
        doc["rotations"][source] = rotation_report(
            args.data, source, shipped=args.model, rotations=args.rotations, preset=args.preset
        )
        cov = doc["rotations"][source]["served"]["coverage"]
        print(f"{source}: coverage as served " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    write_markdown(doc, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
