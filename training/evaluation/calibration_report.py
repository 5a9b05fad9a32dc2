"""Coverage of ``radius90_km`` in region and on every leave-one-region-out rotation
(reports/calibration.*), the normalised radius (sidecar format 2) against the old cell table.

    python -m training.evaluation.calibration_report --data var/dataset \
        --model models/cnn_ppo_actor.onnx --rotations var/m2/rot-final --seeds 0,1,2 \
        --out reports/calibration

In region: the shipped model with its sidecar's calibration (refitted with the current
:func:`training.evaluation.calibration.calibrate` when the sidecar is format 1), tested on the
judged replay of the test voyages. For each tracktable source file S (the rotation "hold S out"):

1. the model: ``--rotation-model S=PATH``, else ``ROTATIONS/holdout-S/model-s0/cnn_ppo_actor.onnx``
   (trained without S), else the shipped model (then only the radius is held out);
2. the radius: always refitted here with the current ``calibrate`` through the service's own
   forecasting, on the rotation model's own validation windows (its rotation dataset, split and
   seed: :func:`training.evaluation.calibration.run_validation_windows`), or for the shipped model
   on those ``vts train --holdout-source S`` would hold out;
3. the test: the judged replay (:func:`training.evaluation.replay.replay_samples`) of every voyage
   of S: raw reports through the service's window store, the API's forecast
   (:func:`service.forecasting.forecast_tracks` with that calibration: the model, or the fallback
   the service picks) at every hourly origin with 10 h behind and 4 h ahead of continuous track,
   each point compared with the cleaned track at its time.

Reported per test and horizon, new and old (``RadiusCalibration.table_only``) from the same
forecasts: coverage (share of true positions within ``radius90_km``) as served, the mean radius,
the fallbacks' radii on every sample, stopped and moving vessels; the normalised fits; ``--seeds``
the other seeds' rotation models; the variants of the fit that were tried (:data:`VARIANTS`); the
service's live recalibration replayed in time order (:func:`live_scale`) beside ACI, simulated
(:func:`aci_multiplier`); and a centre recalibrating on its own earlier voyages. The bar is
85-95 % at every horizon.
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
from service.core.uncertainty import (
    DEFAULT_EVIDENCE,
    EVIDENCE,
    RECALIBRATION_MIN_N,
    RECALIBRATION_WINDOW,
    Evidence,
    RadiusCalibration,
    conservative_radius_km,
    radius90_km,
    recalibration_multiplier,
    served_multipliers,
    situation_of,
)
from service.forecasting import forecast_tracks, speed_hint_kn
from service.predictor import OnnxPolicy
from training.evaluation.calibration import (
    DEFAULT_POOLING,
    POOLINGS,
    Pooling,
    calibrate,
    run_validation_seed,
    run_validation_windows,
    service_forecaster,
    validation_windows,
    window_sources,
)
from training.provenance import code_revision

#: The coverage bar of the issue, per horizon.
BAR = (0.85, 0.95)
#: Step (log scale, per scored point) of the adaptive conformal multiplier (simulation only:
#: service.recalibration says why the service does not step a multiplier on its misses).
ACI_GAMMA = 0.05
#: Bounds of the adaptive conformal multiplier.
ACI_BOUNDS = (0.5, 3.0)
#: ACI steps the report also shows (sensitivity).
ACI_GAMMAS_TRIED = (0.01, 0.02, 0.05, 0.1)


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
    data: Path,
    source: str,
    *,
    shipped: Path,
    rotations: Path,
    preset: str,
    model: Path | None = None,
    evidence: tuple[Evidence, ...] = DEFAULT_EVIDENCE,
    cross_file: bool = False,
    pooling: Pooling = DEFAULT_POOLING,
) -> dict[str, Any]:
    """Coverage of one rotation (hold ``source`` out); see the module docstring. ``model``: the
    rotation's model (default: ``rotations/holdout-SOURCE/model-s0``, else the shipped one);
    ``pooling``: how the fit pools the calibration files (``calibrate``)."""
    from training.data.dataset import load_dataset

    e_model = model or rotations / f"holdout-{source}" / "model-s0" / "cnn_ppo_actor.onnx"
    held_out_model = e_model.is_file()
    model_path = e_model if held_out_model else shipped
    policy = OnnxPolicy(model_path)
    ds = load_dataset(data)
    # Always refit here (the current calibrate: table and normalised radii) on the validation
    # voyages of the other two files, whatever the rotation model's own sidecar carries: a
    # rotation model's own validation voyages (its dataset, drawn with its seed), else (the
    # shipped model) those vts train --holdout-source would hold out.
    cal_data: Path = data
    seed: int | None = None
    training = policy.card.training
    root = Path(str(training.get("dataset", {}).get("root") or ""))
    if held_out_model and (root / "manifest.json").is_file():
        cal_data, seed = root, run_validation_seed(training)
        windows = run_validation_windows(root, training)
    else:
        windows = validation_windows(data, preset, holdout_source=source)
    cal_ds = ds if cal_data == data else load_dataset(cal_data)
    assert source not in set(window_sources(cal_data, windows).tolist()), "held-out file in cal"
    table = calibrate(
        service_forecaster(policy, points=cal_ds.points),
        windows,
        groups=window_sources(cal_data, windows) if cross_file or pooling != "windows" else None,
        pooling=pooling,
        evidence=evidence,
        source={"holdout": source},
    )
    from training.evaluation.cross_region import held_out_split

    judged = judged_coverage(ds.voyages.with_columns(held_out_split(source)), policy, table)
    return {
        "model": str(model_path),
        "model_version": policy.version,
        "model_held_out": held_out_model,
        "table": {
            "fitted_here": True,
            "calibration_data": str(cal_data),
            "validation_seed": seed,
            "windows": table.source.get("windows"),
            "methods": {m: t.n for m, t in table.methods.items()},
            "normalised": {m: n.model_dump(mode="json") for m, n in table.normalised.items()},
        },
        **judged,
        **_bars(judged),
    }


#: Variants of the normalised fit the report also scores: (label, candidate evidence, pick the
#: evidence across source files rather than the sharpest).
VARIANTS: tuple[tuple[str, tuple[Evidence, ...], bool], ...] = (
    ("sharpest of four", EVIDENCE, False),
    ("picked across source files", EVIDENCE, True),
)


#: What the report says of each pooling of the calibration files (``--pooling``).
POOLING_TEXT: dict[str, str] = {
    "windows": "The q_k pool the calibration windows of every file, each window once (what "
    "`vts export` does).",
    "files": "The q_k weight the calibration files equally (`--pooling files`: the quantile of "
    "the equal mixture of the files' scores, each with its finite-sample rank), so a large file "
    "does not set the radius of the others.",
    "worst": "The q_k are the largest of the calibration files' own quantiles (`--pooling "
    "worst`: each file covered on its own).",
}


def _evidence_of(result: dict[str, Any]) -> str:
    fit = result.get("table", {}).get("normalised", {}).get("cnn-ppo")
    return str(fit["evidence"]) if fit else "-"


def _bars(judged: dict[str, Any]) -> dict[str, Any]:
    lo, hi = BAR
    return {
        "served_meets_bar": [lo <= c <= hi for c in judged["served"]["coverage"]],
        "table_only_meets_bar": [lo <= c <= hi for c in judged["table_only"]["served"]["coverage"]],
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
    judged = judged_coverage(voyages, policy, table)
    return {
        "calibration_voyages": n_cal,
        "calibration_windows": len(windows),
        "test_voyages": len(test_ids),
        **judged,
        **_bars(judged),
    }


def live_scale(
    errors: np.ndarray,
    radius: np.ndarray,
    origin_t_s: np.ndarray,
    groups: np.ndarray | None = None,
    *,
    window: int = RECALIBRATION_WINDOW,
    min_n: int = RECALIBRATION_MIN_N,
    coverage: float = 0.9,
) -> np.ndarray:
    """``[S, H]`` the multiplier of the (sidecar) radius each forecast is served with under the
    service's live recalibration (:mod:`service.recalibration`), replayed in time order: for
    each forecast, :func:`service.core.uncertainty.recalibration_multiplier` of error / radius
    over the ``window`` most recent points of its horizon (and of its group, when ``groups``
    is given: e.g. stopped or moving; the service has none) that had come true before its
    origin (1 until there are ``min_n``), then, as served,
    :func:`service.core.uncertainty.served_multipliers`: a horizon short of ``min_n`` points
    takes the widening of the nearest shorter one that has them."""
    own = np.ones_like(radius)
    points = np.zeros(radius.shape, np.int64)
    order = np.argsort(origin_t_s, kind="stable")
    same = np.zeros(len(origin_t_s), np.int64) if groups is None else groups
    for k in range(radius.shape[1]):
        due = origin_t_s + 3600.0 * (k + 1)
        ratio = errors[:, k] / radius[:, k]
        by_due = np.argsort(due, kind="stable")
        for i in order:
            known = by_due[(due[by_due] <= origin_t_s[i])]
            known = known[np.isfinite(ratio[known]) & (same[known] == same[i])][-window:]
            own[i, k] = recalibration_multiplier(ratio[known], coverage=coverage, min_n=min_n)
            points[i, k] = known.size
    return np.stack([served_multipliers(own[i], points[i], min_n=min_n) for i in range(len(own))])


def aci_multiplier(
    errors: np.ndarray,
    radius: np.ndarray,
    origin_t_s: np.ndarray,
    gamma: float = ACI_GAMMA,
    *,
    coverage: float = 0.9,
    bounds: tuple[float, float] = ACI_BOUNDS,
) -> np.ndarray:
    """``[S, H]`` the multiplier of the radius each forecast would have been served with under
    adaptive conformal inference (Gibbs & Candes 2021) run on the deployment's own verification,
    one per horizon: at every point scored, in the order of its due time, ``log m += gamma *
    (miss - (1 - coverage))`` (bounded), ``miss`` saying the true position fell outside the
    radius times the multiplier that forecast was served with; a forecast issued at ``t`` gets
    the multiplier after every point due by ``t``. ``gamma = 0`` serves the radius unchanged.
    Simulated only (:mod:`service.recalibration` says why the service does not serve it)."""
    out = np.ones_like(radius)
    issue = np.argsort(origin_t_s, kind="stable")
    for k in range(radius.shape[1]):
        due = origin_t_s + 3600.0 * (k + 1)
        scored = np.argsort(due, kind="stable")
        log_m, j = 0.0, 0
        for i in issue:
            while j < scored.size and due[scored[j]] <= origin_t_s[i]:
                d = scored[j]
                if np.isfinite(errors[d, k]):
                    miss = float(errors[d, k] > radius[d, k] * out[d, k])
                    log_m = float(
                        np.clip(log_m + gamma * (miss - (1.0 - coverage)), *np.log(bounds))
                    )
                j += 1
            out[i, k] = np.exp(log_m)
    return out


def judged_coverage(
    voyages: pl.DataFrame,
    policy: OnnxPolicy,
    table: RadiusCalibration,
    *,
    aci_gamma: float = ACI_GAMMA,
) -> dict[str, Any]:
    """Coverage of ``table``'s radii on the judged replay of the ``test`` voyages: as served, by
    served method, and the fallbacks' tables on every sample; the same for ``table`` without its
    normalised radii (``table_only``: what a format-1 sidecar serves, the previous method)."""
    from training.data.readers import tracktable_sources
    from training.evaluation.replay import replay_samples

    files = tracktable_sources()
    rep = replay_samples(voyages, files, split="test", keep_tracks=True)
    out = _score(rep, policy, table, aci_gamma=aci_gamma)
    out["table_only"] = _score(rep, policy, table.table_only(), aci_gamma=aci_gamma)
    out["replay"] = rep.stats.to_dict()
    return out


def _score(
    rep: Any, policy: OnnxPolicy, table: RadiusCalibration, *, aci_gamma: float
) -> dict[str, Any]:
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
    # As the service serves it: never past the 30 kn bound (service.core.uncertainty).
    bound = conservative_radius_km(lat, lon, o_lat, o_lon)
    online = _coverage(
        errors, np.minimum(radius * live_scale(errors, radius, rep.origin_t_s), bound)
    )
    online_by_motion = _coverage(
        errors,
        np.minimum(
            radius * live_scale(errors, radius, rep.origin_t_s, stopped.astype(np.int64)), bound
        ),
    )
    aci = _coverage(errors, radius * aci_multiplier(errors, radius, rep.origin_t_s, aci_gamma))
    aci_tried = {
        str(g): _coverage(errors, radius * aci_multiplier(errors, radius, rep.origin_t_s, g))[
            "coverage"
        ]
        for g in ACI_GAMMAS_TRIED
    }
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
        "live_rescaled_by_motion": online_by_motion,
        "aci": aci,
        "aci_tried": aci_tried,
        "by_motion": by_motion,
        "by_method": by_method,
        "fallback_tables": fallbacks,
    }


def _row(values: list[float], pct: bool) -> str:
    return " / ".join(f"{100 * v:.1f} %" if pct else f"{v:.2f}" for v in values)


def _met(coverage: list[float]) -> str:
    return "met" if all(BAR[0] <= c <= BAR[1] for c in coverage) else "**missed**"


def _tests(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(label, model, result) of the in-region test and every rotation."""
    out = [("in region (test voyages)", f"shipped {doc['in_region_model']}", doc["in_region"])]
    for source, r in doc["rotations"].items():
        model = (
            f"rotation model {r['model_version']}"
            if r["model_held_out"]
            else "shipped (table held out only)"
        )
        out.append((f"{source} held out", model, r))
    return out


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report as Markdown."""
    row = _row
    lines = [
        "# Calibration of radius90_km: coverage in region and on every leave-one-region-out "
        "rotation",
        "",
        f"Command: `{doc['command']}` (code {doc['code_revision'][:12]}; machine load at start "
        f"{doc.get('load', '?')}).",
        "",
        "Two radii, both split-conformal with the finite-sample rank "
        "(`ceil((n + 1) * 0.9)`-th smallest score), fitted on the validation voyages (in region: "
        "of all files; for a rotation: of the other two files) through the service's own "
        "forecasting:",
        "",
        "- **old** (sidecar format 1, `table_only`): the radius itself per method x horizon x "
        "speed x constant-velocity back-test cell;",
        "- **new** (format 2, `normalised`): per method and horizon k, the conformal quantile "
        "q_k of error / scale with scale = 0.5 km + the vessel's own evidence from the 10 h "
        "behind the origin (`service.core.uncertainty.evidence_km`; `reach`, its largest "
        "k-hour move, for every method, unless a variant below says otherwise); radius = q_k x "
        "scale (Papadopoulos 2002; Lei et al. 2018 normalised split conformal). No parameter is "
        "fitted besides q_k. Vessels without the evidence (under 5 h of track) get the old "
        "table. " + POOLING_TEXT[doc.get("pooling", "windows")],
        "",
        "Test: the judged replay of the test voyages through the service's window store, the "
        "API's forecast (model or fallback, as served) at every hourly origin. Coverage = share "
        "of true positions within radius90_km, at 1 / 2 / 3 / 4 h. Bar: 85-95 % at every "
        "horizon. Rotations use each rotation's own model trained without the held-out file "
        "where one is given (`--rotation-model` or the `--rotations` folder), else the shipped "
        "model (then only the radius is held out, and the model saw the held-out file's "
        "training voyages).",
        "",
        "## Coverage and mean radius, old vs new",
        "",
        "| test | model | samples | radius | coverage as served | mean radius km | bar |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, model, r in _tests(doc):
        for name, res in (("old (table)", r["table_only"]), ("new (normalised)", r)):
            sv = res["served"]
            lines.append(
                f"| {label} | {model} | {r['samples']} | {name} | {row(sv['coverage'], True)} | "
                f"{row(sv['mean_radius_km'], False)} | {_met(sv['coverage'])} |"
            )
    lines += [
        "",
        "RMSE of the served forecasts (km, 1-4 h): "
        + "; ".join(f"{label}: {row(r['served']['rmse_km'], False)}" for label, _, r in _tests(doc))
        + ".",
        "",
        "## The normalised fits",
        "",
        "| fitted for | method | evidence | q per horizon | calibration windows | "
        "worst cross-file coverage gap of each candidate | mean radius of each (km) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    fits = [("in region", doc["in_region_fit"])] + [
        (f"{source} held out", r["table"]["normalised"]) for source, r in doc["rotations"].items()
    ]
    for label, fit in fits:
        for method, f in fit.items():
            cands = ", ".join(
                f"{k} {v:.1f}" for k, v in sorted(f["candidates_mean_radius_km"].items())
            )
            gaps = ", ".join(
                f"{k} {100 * v:.1f} pt"
                for k, v in sorted(f.get("candidates_cross_group_gap", {}).items())
            )
            lines.append(
                f"| {label} | {method} | {f['evidence']} | {row(f['quantile'], False)} | "
                f"{f['n']} | {gaps or '-'} | {cands} |"
            )
    lines += [
        "",
        "## By served method, and the fallbacks' radii on every sample (new)",
        "",
        "| test | method | samples | coverage | mean radius km |",
        "| --- | --- | --- | --- | --- |",
    ]
    for label, _, r in _tests(doc):
        for m, c in r["by_method"].items():
            lines.append(
                f"| {label} | {m} (served) | {c['samples']} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} |"
            )
        for m, c in r["fallback_tables"].items():
            lines.append(
                f"| {label} | {m} (every sample) | {c['n'][0]} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} |"
            )
    lines += [
        "",
        "## Stopped and moving vessels (new, as served)",
        "",
        "| test | vessels | samples | coverage | mean radius km | 90th percentile error km |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for label, _, r in _tests(doc):
        for motion, c in r["by_motion"].items():
            lines.append(
                f"| {label} | {motion} | {c['n'][0]} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} | {row(c['p90_error_km'], False)} |"
            )
    gamma = doc.get("aci_gamma", ACI_GAMMA)
    lines += [
        "",
        "## Live recalibration from the verification, replayed in time order",
        "",
        "What recalibrating on the deployment's own verification adds, replayed in time order on "
        "each test (each forecast served with what was known at its origin). **live "
        "recalibration (served)**: what the service does (`service.recalibration`, "
        "`live_scale`): per horizon, the radius times the conformal quantile of error / radius "
        f"over the {RECALIBRATION_WINDOW} most recent points already come true, once there are "
        f"{RECALIBRATION_MIN_N}; the same **by motion** (stopped or moving, a quantile each; not "
        "served); **ACI** (adaptive conformal inference, Gibbs & Candes 2021, simulated, not "
        "served: its steps depend on the traffic, `service/recalibration.py`), one multiplier per "
        "horizon, `log m += gamma * (miss - 0.1)` at every "
        f"point as it comes true (gamma = {gamma}, m bounded to {ACI_BOUNDS[0]}-{ACI_BOUNDS[1]}). "
        "Through the running service: `reports/live-recalibration.md`.",
        "",
        "| test | variant | coverage | mean radius km | bar |",
        "| --- | --- | --- | --- | --- |",
    ]
    for label, _, r in _tests(doc):
        for name, c in (
            ("new, sidecar only", r["served"]),
            ("new + live recalibration (served)", r["live_rescaled"]),
            ("new + live recalibration by motion", r["live_rescaled_by_motion"]),
            ("new + ACI", r["aci"]),
            ("old + ACI", r["table_only"]["aci"]),
        ):
            lines.append(
                f"| {label} | {name} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} | {_met(c['coverage'])} |"
            )
    lines += [
        "",
        "ACI step sensitivity (new radius, coverage 1-4 h per test; chosen a priori: "
        f"gamma = {gamma}):",
        "",
        "| gamma | " + " | ".join(label for label, _, _ in _tests(doc)) + " |",
        "| --- |" + " --- |" * len(_tests(doc)),
    ]
    for g in (str(x) for x in ACI_GAMMAS_TRIED):
        covs = [r["aci_tried"][g] for _, _, r in _tests(doc)]
        lines.append(f"| {g} | " + " | ".join(row(c, True) for c in covs) + " |")
    if doc.get("seeds"):
        lines += [
            "",
            "## Seed spread of the rotation models (as served)",
            "",
            "The same test with each seed's rotation model (each fitted on its own validation "
            "voyages): how much of the coverage is the model's seed and the small test, not the "
            "radius.",
            "",
            "| held out | seed | model | cnn-ppo evidence | new coverage | new mean radius km | "
            "old coverage | new + live recalibration (served) | new bar | with live "
            "recalibration |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        in_bar = {"new": 0, "old": 0, "live": 0, "all": 0}
        for source, by_seed in doc["seeds"].items():
            for seed, r in by_seed.items():
                c, o = r["served"]["coverage"], r["table_only"]["coverage"]
                live = r.get("live_rescaled", {}).get("coverage", [])
                in_bar["new"] += sum(BAR[0] <= x <= BAR[1] for x in c)
                in_bar["old"] += sum(BAR[0] <= x <= BAR[1] for x in o)
                in_bar["live"] += sum(BAR[0] <= x <= BAR[1] for x in live)
                in_bar["all"] += len(c)
                lines.append(
                    f"| {source} | {seed} | {r['model_version']} | {r['cnn-ppo evidence']} | "
                    f"{row(c, True)} | {row(r['served']['mean_radius_km'], False)} | "
                    f"{row(o, True)} | {row(live, True)} | {_met(c)} | "
                    f"{_met(live) if live else '-'} |"
                )
        lines += [
            "",
            f"Horizons within the bar over these rotation x seed tests: new {in_bar['new']} of "
            f"{in_bar['all']}, old {in_bar['old']} of {in_bar['all']}, new with the live "
            f"recalibration (as the service serves it, replayed in time order) {in_bar['live']} "
            f"of {in_bar['all']}.",
        ]
    if doc.get("variants"):
        lines += [
            "",
            "## Variants of the normalised fit that were tried (as served)",
            "",
            "The shipped design reads `reach` (the largest k-hour move) for every method (what "
            "`vts export` does). Tried as well, on the same tests (so the figures above are not "
            "an untouched estimate of a design chosen blind; the first design was the sharpest "
            "of four, and `reach` replaced it because its worst under-coverage over the rotation "
            "x seed tests was the least bad): each method's evidence picked as the sharpest of "
            "the four candidates on the calibration windows (the largest k-hour move, k x the "
            "largest 1-hour move, the RMS of the k-hour moves, the RMS of constant velocity's "
            "k-hour back-test), and picked as the one whose coverage carries best between the "
            "calibration windows' source files (the smallest worst |coverage - 90 %| when q is "
            "fitted on all files but one and tested on that one). The evidence of the model's "
            "radius is named.",
            "",
            "| variant | test | cnn-ppo evidence | coverage | mean radius km | bar |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        base = {label: r for label, _, r in _tests(doc)}
        for label, r in base.items():
            ev = (
                _evidence_of(r)
                if "held out" in label
                else doc["in_region_fit"].get("cnn-ppo", {}).get("evidence", "-")
            )
            c = r["served"]
            lines.append(
                f"| shipped: reach | {label} | {ev} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} | {_met(c['coverage'])} |"
            )
        for variant, tests in doc["variants"].items():
            for label, r in tests.items():
                c = r["served"]
                lines.append(
                    f"| {variant} | {label} | {r['cnn-ppo evidence']} | "
                    f"{row(c['coverage'], True)} | {row(c['mean_radius_km'], False)} | "
                    f"{_met(c['coverage'])} |"
                )
    lines += [
        "",
        "## Recalibrated on the region's own earlier voyages",
        "",
        "What a centre does with its own data (`python -m training.evaluation.calibration "
        "--data <its prepared dataset>`): fitted on every window of the earliest half of the "
        "file's voyages (by start time), the judged replay of the later half as the test, with "
        "the shipped model (so only the time order is held out).",
        "",
        "| region | calibration voyages / windows | test voyages | samples | radius | "
        "coverage as served | mean radius km | bar |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for source, r in doc["local"].items():
        for name, res in (("old", r["table_only"]), ("new", r)):
            c = res["served"]
            lines.append(
                f"| {source} | {r['calibration_voyages']} / {r['calibration_windows']} | "
                f"{r['test_voyages']} | {r['samples']} | {name} | {row(c['coverage'], True)} | "
                f"{row(c['mean_radius_km'], False)} | {_met(c['coverage'])} |"
            )

    def misses(res: dict[str, Any]) -> list[str]:
        cov = res["served"]["coverage"]
        return [
            f"{k + 1} h ({100 * c:.1f} %)" for k, c in enumerate(cov) if not BAR[0] <= c <= BAR[1]
        ]

    lines += ["", "## Verdict", ""]
    for label, _, r in _tests(doc):
        new_m, old_m = misses(r), misses(r["table_only"])
        live_m = misses({"served": r["live_rescaled"]})
        lines.append(
            f"- {label}: new "
            + (
                "**meets the bar** at every horizon"
                if not new_m
                else "misses at " + ", ".join(new_m)
            )
            + "; old "
            + ("met it" if not old_m else "missed at " + ", ".join(old_m))
            + "; new with the live recalibration "
            + ("meets it" if not live_m else "misses at " + ", ".join(live_m))
            + "."
        )
    for note in doc.get("notes", []):
        lines += ["", note]
    lines.append("")
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """Write ``OUT.json`` and ``OUT.md`` (see the module docstring)."""
    import os

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--model", type=Path, default=Path("models/cnn_ppo_actor.onnx"))
    parser.add_argument("--rotations", type=Path, default=Path("var/rotations"))
    parser.add_argument(
        "--rotation-model",
        action="append",
        default=[],
        metavar="SOURCE=PATH",
        help="the model trained without SOURCE (repeatable; else --rotations/holdout-SOURCE)",
    )
    parser.add_argument("--preset", default="full")
    parser.add_argument("--aci-gamma", type=float, default=ACI_GAMMA)
    parser.add_argument(
        "--evidence",
        default=",".join(DEFAULT_EVIDENCE),
        help="candidate evidence of the normalised scale, comma-separated (default: what vts "
        f"export uses; all: {','.join(EVIDENCE)})",
    )
    parser.add_argument(
        "--select",
        choices=("sharpest", "cross-file"),
        default="sharpest",
        help="how calibrate picks the evidence: the sharpest on the calibration windows (what "
        "vts export does), or the one that carries best between their source files",
    )
    parser.add_argument(
        "--pooling",
        choices=POOLINGS,
        default=DEFAULT_POOLING,
        help="how the normalised fit pools the calibration windows' source files (default: "
        "what vts export does; training.evaluation.calibration.Pooling)",
    )
    parser.add_argument(
        "--variants",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also score the variants of the normalised fit that were tried (VARIANTS)",
    )
    parser.add_argument(
        "--note", action="append", default=[], help="a line for the verdict (repeatable)"
    )
    parser.add_argument(
        "--seeds",
        default="",
        help="comma-separated seeds S: also score ROTATIONS/holdout-SOURCE/model-sS of each "
        "(the seed spread of the rotation models), e.g. 0,1,2",
    )
    parser.add_argument("--out", type=Path, default=Path("reports/calibration"))
    args = parser.parse_args(argv)
    from training.data.dataset import load_dataset

    overrides = dict(item.split("=", 1) for item in args.rotation_model)
    evidence = tuple(e for e in EVIDENCE if e in args.evidence.split(","))
    assert evidence, f"--evidence: none of {EVIDENCE}"
    sources = sorted(load_dataset(args.data).voyages.get_column("source").unique().to_list())
    rot_args = "".join(f" --rotation-model {k}={v}" for k, v in sorted(overrides.items()))
    if evidence != DEFAULT_EVIDENCE:
        rot_args += f" --evidence {','.join(evidence)}"
    if args.select != "sharpest":
        rot_args += f" --select {args.select}"
    if args.pooling != DEFAULT_POOLING:
        rot_args += f" --pooling {args.pooling}"
    if args.seeds:
        rot_args += f" --seeds {args.seeds}"
    doc: dict[str, Any] = {
        "command": "python -m training.evaluation.calibration_report "
        f"--data {args.data} --model {args.model} --rotations {args.rotations}{rot_args} "
        f"--out {args.out}",
        "code_revision": code_revision() or "unknown",
        "load": " / ".join(f"{x:.1f}" for x in os.getloadavg()),
        "bar": list(BAR),
        "pooling": args.pooling,
        "aci_gamma": args.aci_gamma,
        "notes": list(args.note),
        "rotations": {},
    }
    policy = OnnxPolicy(args.model)
    card = ModelCard.load(sidecar_path(args.model))
    shipped = card.calibration
    if (
        shipped is None
        or not shipped.normalised
        or args.select != "sharpest"
        or evidence != DEFAULT_EVIDENCE
        or shipped.source.get("pooling", "windows") != args.pooling
    ):
        # A format-1 sidecar: fit the current calibration on its run's validation voyages.
        name = str(card.training.get("preset") or args.preset)
        windows = run_validation_windows(args.data, {**card.training, "preset": name})
        shipped = calibrate(
            service_forecaster(policy, points=load_dataset(args.data).points),
            windows,
            groups=window_sources(args.data, windows)
            if args.select == "cross-file" or args.pooling != "windows"
            else None,
            pooling=args.pooling,
            evidence=evidence,
            source={"split": "validation voyages of vts train", "preset": name},
        )
    doc["in_region_model"] = policy.version
    doc["in_region_fit"] = {m: n.model_dump(mode="json") for m, n in shipped.normalised.items()}
    doc["in_region"] = judged_coverage(
        load_dataset(args.data).voyages, policy, shipped, aci_gamma=args.aci_gamma
    )
    cov = doc["in_region"]["served"]["coverage"]
    print("in region (test voyages): " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    doc["local"] = {}
    for source in sources:
        doc["local"][source] = local_report(args.data, source, shipped=args.model)
        cov = doc["local"][source]["served"]["coverage"]
        print(f"{source} recalibrated locally: " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    for source in sources:
        given = overrides.get(source)
        doc["rotations"][source] = rotation_report(
            args.data,
            source,
            shipped=args.model,
            rotations=args.rotations,
            preset=args.preset,
            model=Path(given) if given else None,
            evidence=evidence,
            cross_file=args.select == "cross-file",
            pooling=args.pooling,
        )
        cov = doc["rotations"][source]["served"]["coverage"]
        print(f"{source}: coverage as served " + " / ".join(f"{100 * c:.1f} %" for c in cov))
    doc["seeds"] = {}
    for seed in [int(x) for x in args.seeds.split(",") if x.strip()]:
        for source in sources:
            path = args.rotations / f"holdout-{source}" / f"model-s{seed}" / "cnn_ppo_actor.onnx"
            if not path.is_file():
                continue
            r = rotation_report(
                args.data,
                source,
                shipped=args.model,
                rotations=args.rotations,
                preset=args.preset,
                model=path,
                evidence=evidence,
                cross_file=args.select == "cross-file",
                pooling=args.pooling,
            )
            doc["seeds"].setdefault(source, {})[str(seed)] = {
                "model_version": r["model_version"],
                "served": r["served"],
                "table_only": r["table_only"]["served"],
                "live_rescaled": r["live_rescaled"],
                "cnn-ppo evidence": _evidence_of(r),
            }
        print(f"seed {seed} done")
    doc["variants"] = {}
    if args.variants:
        windows = run_validation_windows(
            args.data, {**card.training, "preset": card.training.get("preset") or args.preset}
        )
        points = load_dataset(args.data).points
        for label, ev, cross in VARIANTS:
            fitted = calibrate(
                service_forecaster(policy, points=points),
                windows,
                groups=window_sources(args.data, windows) if cross else None,
                evidence=ev,
            )
            in_region = judged_coverage(load_dataset(args.data).voyages, policy, fitted)
            in_region["table"] = {
                "normalised": {m: n.model_dump(mode="json") for m, n in fitted.normalised.items()}
            }
            tables = {"in region (test voyages)": in_region}
            for source in sources:
                given = overrides.get(source)
                tables[f"{source} held out"] = rotation_report(
                    args.data,
                    source,
                    shipped=args.model,
                    rotations=args.rotations,
                    preset=args.preset,
                    model=Path(given) if given else None,
                    evidence=ev,
                    cross_file=cross,
                )
            doc["variants"][label] = {
                test: {"served": r["served"], "cnn-ppo evidence": _evidence_of(r)}
                for test, r in tables.items()
            }
            print(f"variant {label} done")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    write_markdown(doc, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
