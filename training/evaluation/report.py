"""``reports/evaluation.md``: the evaluation document in words and tables.

Everything here is formatting of the JSON document written beside it (``evaluation.json``); no
number is computed that the JSON does not hold, except the best kinematic baseline per horizon,
which is a minimum over rows the JSON holds.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

MODEL = "CNN-PPO"
KINEMATIC = ("stay-put", "constant velocity", "dead reckoning", "dead reckoning (current velocity)")


def _split_words(dataset: Mapping[str, Any]) -> str:
    """The run's split in words (``vts train --split``, as ``vts evaluate`` applied it)."""
    split = dataset.get("split") or {}
    if split.get("kind") == "time":
        cut = dt.datetime.fromtimestamp(float(split["cut_s"]), dt.UTC)
        return f"the run's time split: origins from {cut:%Y-%m-%d %H:%M} UTC on"
    if split.get("holdout_source"):
        return f"the run's held-out file {split['holdout_source']}"
    return "the dataset's test voyages"


def _capped(dataset: Mapping[str, Any]) -> str:
    """ ", drawn at random from N (the cap)" where the baselines' fit windows were capped."""
    available = dataset.get("train_windows_available")
    if available is None or available <= dataset["train_windows"]:
        return ""
    return f"; drawn at random from {available:,}, `--max-train-windows`"


def _f(value: Any, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}"
    return str(value)


def _row(cells: Sequence[Any]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows), ""]


def _order(tables: Mapping[str, Any], methods: Mapping[str, Any]) -> list[str]:
    """CNN-PPO first, then by family (neural, statistical, kinematic), then by name order seen."""
    rank = {"neural": 1, "statistical": 2, "kinematic": 3}
    names = list(tables)
    return sorted(
        names,
        key=lambda n: (
            n != MODEL,
            rank.get(methods.get(n, {}).get("family", ""), 9),
            names.index(n),
        ),
    )


def _paper(name: str, horizon: int, paper: Mapping[str, Mapping[str, float]]) -> str:
    value = paper.get(name, {}).get(str(horizon))
    return _f(value) if value is not None else ""


def _best_kinematic(rows_by_method: Mapping[str, Any], k: int) -> tuple[str, float] | None:
    cands = [
        (m, rows[k]["rmse_km"])
        for m, rows in rows_by_method.items()
        if m in KINEMATIC and rows[k]["rmse_km"] is not None
    ]
    return min(cands, key=lambda c: c[1]) if cands else None


def _provenance(name: str, method: Mapping[str, Any]) -> str:
    if name == MODEL:
        return "exported ONNX"
    if method.get("info", {}).get("checkpoint"):
        return "run checkpoint"
    return "cache (earlier run)" if method.get("cached") else "this run"


def _versus_kinematic(rows_by_method: Mapping[str, Any], name: str) -> str:
    """``name``'s RMSE relative to the best kinematic baseline, per horizon, in words."""
    if name not in rows_by_method:
        return ""
    parts = []
    for k, row in enumerate(rows_by_method[name]):
        best = _best_kinematic(rows_by_method, k)
        if best is None or not best[1]:
            return ""
        pct = 100.0 * (row["rmse_km"] - best[1]) / best[1]
        parts.append(f"{k + 1} h {pct:+.0f} % vs {best[0]}")
    return f"{name} against the best kinematic baseline (RMSE): " + ", ".join(parts) + "."


def _verdict(doc: Mapping[str, Any], set_name: str) -> list[str]:
    comps = doc.get("comparisons", {}).get(set_name, [])
    tables = doc["tables"].get(set_name, {})
    if not comps or MODEL not in tables:
        return ["No CNN-PPO comparison on this sample set.", ""]
    lines = []
    horizons = sorted({c["horizon_h"] for c in comps})
    for h in horizons:
        rmse = tables[MODEL][h - 1]["rmse_km"]
        at_h = [c for c in comps if c["horizon_h"] == h]
        beaten = [c["other"] for c in at_h if c["beats"]]
        tied = [c["other"] for c in at_h if not c["beats"] and c["ci95_low_km"] <= 0]
        lost = [c["other"] for c in at_h if c["ci95_low_km"] > 0]
        head = []
        if beaten:
            head.append(f"beats {', '.join(beaten)}")
        if tied:
            head.append(f"does NOT clearly beat {', '.join(tied)} (within noise)")
        if lost:
            head.append(f"LOSES to {', '.join(lost)}")
        lines.append(f"- **{h} h** (CNN-PPO RMSE {_f(rmse)} km): {'; '.join(head)}.")
        lines.extend(f"    - {c['words']}" for c in at_h)
    lines.append("")
    return lines


def _goal(doc: Mapping[str, Any]) -> list[str]:
    """The issue's goal on the test voyages, met or not, from the comparisons."""
    comps = doc.get("comparisons", {}).get("test", [])
    if not comps:
        return []
    missed = [c for c in comps if not c["beats"]]
    if not missed:
        return [
            "**Goal met** on the test voyages: CNN-PPO beats "
            + ", ".join(sorted({c["other"] for c in comps}))
            + " at every horizon (95 % intervals below zero).",
            "",
        ]
    by_other: dict[str, list[int]] = {}
    for c in missed:
        by_other.setdefault(c["other"], []).append(c["horizon_h"])
    return [
        "**Goal NOT met** on the test voyages (issue 3: beat stay-put, constant velocity and "
        "Kalman at every horizon, and the supervised CNN): no significant win over "
        + "; ".join(f"{o} at {', '.join(f'{h} h' for h in hs)}" for o, hs in by_other.items())
        + ". Where the RMSE is lower but the interval straddles zero, the test split (few "
        "voyages) cannot tell the methods apart.",
        "",
    ]


def _horizon_rows(tables: Mapping[str, Any], methods: Mapping[str, Any]) -> list[list[Any]]:
    rows = []
    for name in _order(tables, methods):
        r = tables[name]
        rows.append(
            [f"**{name}**" if name == MODEL else name]
            + [f"{_f(x['rmse_km'])} / {_f(x['mean_km'])} / {_f(x['median_km'])}" for x in r]
        )
    return rows


def write_markdown(doc: Mapping[str, Any], path: Path) -> None:
    """Render the evaluation document ``doc`` (the JSON's content) to ``path``."""
    methods = doc["methods"]
    paper = doc["paper_km"]
    sets = doc["sample_sets"]
    model = doc["model"]
    lines: list[str] = [
        "# Evaluation: CNN-PPO against every baseline",
        "",
        f"- Model: `{model['path']}`, version `{model['version']}`, "
        f"sha256 `{model['onnx_sha256']}`",
        f"- Scored through `service.core.rollout.rollout(..., service.predictor.OnnxPolicy(path), "
        f"...)`"
        " (the API's code path); features from the model's sidecar: "
        f"`{model['feature_config']}`",
        f"- Dataset: `{doc['dataset']['root']}` (manifest sha256 "
        f"`{doc['dataset']['manifest_sha256'][:16]}...`), {doc['dataset']['test_windows']} test "
        f"windows from {doc['dataset']['test_voyages']} voyages ({_split_words(doc['dataset'])}); "
        "baselines fitted on "
        f"{doc['dataset']['train_windows']} training windows (the split's training side, "
        "ending before any test origin of a time split, "
        f"start offsets {doc['dataset']['train_offsets_min']} min, the CNN-PPO run's"
        + _capped(doc["dataset"])
        + ")",
        "- The model was trained on this dataset: "
        + {True: "yes", False: "**NO**", None: "unknown"}[doc["dataset"].get("matches_model")]
        + " (the sidecar's dataset manifest hash against this dataset's manifest.json)",
        f"- Command: `{doc['command']}`; code revision `{doc['code_revision']}`; "
        f"written {doc['created_at']}",
        "",
        "Errors are haversine distances (R = 6371.004 km) between a forecast and the true hourly "
        "position. Every method is scored on identical samples; intervals are 95 % cluster "
        "bootstrap intervals over voyages (2000 resamples; windows of one voyage overlap, so "
        "they are resampled together). Dead reckoning needs a reported SOG/COG: the tracktable "
        "files carry positions only, so it is n/a on every sample set here.",
        "",
        "## Verdict",
        "",
        *_goal(doc),
    ]
    test_n = sets.get("test", {})
    lines += [
        f"### Test voyages ({test_n.get('n', 0)} windows with all 4 future hours, "
        f"{test_n.get('voyages', 0)} voyages)",
        "",
        *_verdict(doc, "test"),
    ]
    if "replay" in doc["tables"]:
        rp = sets["replay"]
        lines += [
            f"### Judged protocol: raw test-voyage reports replayed ({rp['n']} forecasts, "
            f"{rp['voyages']} voyages)",
            "",
            *_verdict(doc, "replay"),
        ]

    # Table 1.
    t4 = doc["tables"].get("test", {})
    t1 = doc["tables"].get("test_1h", {})
    lines += [
        "## Table 1: 1 h RMSE (paper Table 1)",
        "",
        f"Test windows with all 4 future hours (n = {test_n.get('n', 0)}); the last column is "
        f"the distance RMSE over every test window with its next hour "
        f"(n = {sets.get('test_1h', {}).get('n', 0)}). Paper: NOAA 2024 cargo traffic (open "
        "sea), a different and much easier data set: compare orderings, not values.",
        "",
    ]
    rows = []
    for name in _order(t4, methods):
        r = t4[name][0]
        rows.append(
            [
                f"**{name}**" if name == MODEL else name,
                _f(r["rmse_lat_deg"], 4),
                _f(r["rmse_lon_deg"], 4),
                _f(r["rmse_km"]),
                _f(t1.get(name, [{}])[0].get("rmse_km")),
                _paper(name, 1, paper),
            ]
        )
    lines += _table(
        [
            "method",
            "lat RMSE (deg)",
            "lon RMSE (deg)",
            "distance RMSE (km)",
            "distance RMSE, all 1 h windows (km)",
            "paper (km)",
        ],
        rows,
    )
    lines += [
        f"Published dead reckoning on open-sea cargo traffic: about "
        f"{_f(doc['published_dead_reckoning_km_1h'])} km at 1 h (DESIGN); n/a here (no SOG/COG).",
        "",
        "## Autoregressive 1-4 h (paper Fig. 7)",
        "",
        "RMSE / mean / median distance (km) per horizon, identical test samples. Paper CNN-PPO: "
        f"{_paper(MODEL, 1, paper)} km at 1 h, {_paper(MODEL, 4, paper)} km at 4 h.",
        "",
    ]
    lines += _table(["method", "1 h", "2 h", "3 h", "4 h"], _horizon_rows(t4, methods))
    best = [_best_kinematic(t4, k) for k in range(4)] if t4 else []
    if best and all(b is not None for b in best):
        lines += [
            "Best kinematic baseline per horizon: "
            + ", ".join(f"{k + 1} h {b[0]} {_f(b[1])} km" for k, b in enumerate(best) if b)
            + ".",
            "",
        ]
    lines += [
        _versus_kinematic(t4, MODEL),
        "",
        "![errors by horizon](figures/fig7_horizon_errors.png)",
        "",
    ]

    if "replay" in doc["tables"]:
        st = doc.get("replay_stats", {})
        lines += [
            "## How the shipped model will be judged: raw reports replayed (DESIGN protocol)",
            "",
            f"The raw reports of the {st.get('voyages')} test voyages, straight from the "
            "dataset's raw files (the bundled tracktable files, or `--raw`; not the resampled "
            "points), replayed in time order into the "
            "service's own in-process window store with the deployed rules (10 h window, "
            f"jumps rejected; {st.get('raw_reports')} reports, {st.get('stored')} accepted, "
            f"rejected by reason {st.get('rejected')}); on the hourly UTC grid, a forecast for "
            "every vessel whose cleaned track (no fix implying over 30 kn) is continuous over "
            "the previous 10 h and the next 4 h, from the stored window's hourly history "
            "anchored at the latest report; truth = the cleaned track interpolated at origin + "
            f"k h. {rp['n']} forecasts from {st.get('voyages_with_samples')} voyages; whole "
            f"hours of stored window behind the origin: {st.get('history_h')}.",
            "",
        ]
        lines += _table(
            ["method", "1 h", "2 h", "3 h", "4 h"],
            _horizon_rows(doc["tables"]["replay"], methods),
        )
        lines += [_versus_kinematic(doc["tables"]["replay"], MODEL), ""]
        api = methods.get("service API (deployed)", {}).get("info", {})
        if api:
            lines += [
                "The row `service API (deployed)` is what `service.forecasting.forecast_tracks` "
                "(the API's forecast) answers from the same stored windows: it answered with "
                f"{api.get('methods')}; where it used the model, its forecasts differ from the "
                f"CNN-PPO row's by at most {_f(api.get('max_km_from_cnn_ppo_row'), 6)} km.",
                "",
            ]
        lines += ["![replay](figures/replay_horizon_errors.png)", ""]

    # Cost.
    lines += [
        "## Training time and single-forecast latency (paper Fig. 8)",
        "",
        "Training: wall time of the fit on this machine's 2 shared CPU cores, the baselines "
        "with 2 torch threads (CNN-PPO: the run's warm start plus PPO, and the supervised CNN, "
        f"from the run's log, {doc.get('train_log', {}).get('threads')} thread(s)). Latency: "
        "median wall time of one vessel's 4 h forecast (four autoregressive steps, feature "
        "building included), one thread; CNN-PPO through "
        "ONNX Runtime, the other neural models through PyTorch eager. The machine is shared by "
        "five engineers, so timings carry load noise.",
        "",
    ]
    rows = []
    for name in _order(methods, methods):
        m = methods[name]
        if m["family"] == "service":
            continue
        fit_log = m.get("info", {}).get("fit_log") or {}
        params = fit_log.get("parameters")
        epochs = (
            f"{fit_log.get('epochs')} ({fit_log.get('best_epoch')})"
            if fit_log.get("epochs")
            else ""
        )
        rows.append(
            [
                name,
                m["family"],
                _f(m["fit_seconds"], 1),
                epochs,
                _f(m["latency_ms"], 3),
                params if params is not None else "",
                _provenance(name, m),
            ]
        )
    lines += _table(
        [
            "method",
            "family",
            "training (s)",
            "epochs (best)",
            "one 4 h forecast (ms)",
            "parameters",
            "fitted",
        ],
        rows,
    )
    lines += ["![cost](figures/fig8_training_time_latency.png)", ""]

    log = doc.get("train_log", {})
    lines += ["## From the training run", ""]
    if not log.get("path"):
        lines += ["No train log found: reward curve and kernel ablation not available.", ""]
    else:
        lines += [
            f"Train log `{log['path']}` (preset `{log.get('preset')}`), delta = "
            f"{_f(log.get('delta_km'))} km (the supervised CNN's mean 1 h training error, the "
            "reward threshold).",
            "",
        ]
        if log.get("matches_model") is False:
            lines += [
                "**Warning: this train log's delta differs from the model sidecar's: the curves "
                "below may come from another run than the scored model.**",
                "",
            ]
        curve = log.get("reward_curve", [])
        if curve:
            k = min(10, len(curve))
            first = sum(float(c.get("mean_reward") or 0.0) for c in curve[:k]) / k
            last = sum(float(c.get("mean_reward") or 0.0) for c in curve[-k:]) / k
            lines += [
                f"PPO reward curve (paper Fig. 6): {len(curve)} updates; mean reward per step "
                f"{_f(first)} over the first {k} updates, {_f(last)} over the last {k} (PPO "
                "starts from the supervised CNN's weights; see the warm-start ablation below).",
                "",
                "![reward](figures/fig6_reward_curve.png)",
                "",
            ]
        kern = log.get("kernel_ablation", [])
        if kern:
            rows = [
                [
                    f"{k.get('c1_kernel')}x{k.get('c1_kernel')}",
                    f"{k.get('c2_kernel')}x{k.get('c2_kernel')}",
                    k.get("params", ""),
                    _f(k.get("train_time_s"), 1),
                    _f(k.get("val_1h_mean_km")),
                    _f(((k.get("test") or {}).get("rmse_km") or [None])[0]),
                ]
                for k in kern
            ]
            lines += ["Conv-kernel ablation (paper Fig. 9), supervised stage:", ""]
            lines += _table(
                ["C1", "C2", "parameters", "training (s)", "val mean 1 h (km)", "test RMSE 1 h"],
                rows,
            )
            lines += ["![kernels](figures/fig9_kernel_ablation.png)", ""]
        seeds = log.get("seed_repeats") or {}
        if seeds.get("runs"):
            rows = [
                [
                    seed,
                    _f(res.get("score_km")),
                    _f(((res.get("test") or {}).get("rmse_km") or [None])[0]),
                    _f(((res.get("test") or {}).get("rmse_km") or [None])[-1]),
                ]
                for seed, res in seeds["runs"].items()
            ]
            lines += [
                f"PPO seed repeats of the run ({seeds.get('note', '')}; shipped seed "
                f"{seeds.get('shipped_seed')}): the spread is the noise floor of any PPO "
                "comparison.",
                "",
            ]
            lines += _table(
                ["seed", "validation score (km)", "test RMSE 1 h (km)", "test RMSE 4 h (km)"],
                rows,
            )
        abl = log.get("ablations", {})
        rows = []
        for group, spec in abl.items():
            if not isinstance(spec, dict) or not isinstance(spec.get("arms"), dict):
                continue
            for arm, res in spec["arms"].items():
                test = (res.get("test") or {}).get("rmse_km") or [None] * 4
                rows.append(
                    [
                        group,
                        f"**{arm}** (kept)" if arm == spec.get("main") else arm,
                        _f(res.get("score_km")),
                        _f(test[0]),
                        _f(test[-1]),
                        _f(res.get("train_time_s"), 0),
                    ]
                )
        if rows:
            lines += [
                "Ablations of the run, equal PPO budget per arm "
                f"({abl.get('budget_updates')} updates); the validation score chose, the test "
                "columns (the run's own test scoring, all windows per horizon) are for reading "
                "only:",
                "",
            ]
            lines += _table(
                [
                    "ablation",
                    "arm",
                    "validation score (km)",
                    "test RMSE 1 h (km)",
                    "test RMSE 4 h (km)",
                    "training (s)",
                ],
                rows,
            )

    lines += [
        "## Trajectories (paper Fig. 10)",
        "",
        "Test samples taken at the 25/50/75/90 % quantiles of CNN-PPO's 4 h error (not "
        "chosen by eye), with the 10 h history, the truth and each method's 1-4 h forecast.",
        "",
        "![trajectories](figures/fig10_trajectories.png)",
        "",
    ]

    cross = doc.get("cross_region")
    if cross:
        lines += [
            "## Cross-region: train on two tracktable files, test on the third",
            "",
            cross.get("cnn_ppo", ""),
            "Each held-out file's windows with all 4 future hours (both splits); every baseline "
            "fitted on both splits of the other two files, at the run's start offsets (neural "
            "fits with a "
            f"{_f(doc['config'].get('cross_budget_s'), 0)} s budget each).",
            "",
        ]
        for rot in cross.get("rotations", []):
            if "table" not in rot:
                lines += [f"- {rot.get('test_source')}: skipped ({rot.get('skipped')})", ""]
                continue
            lines += [
                f"### Test on {rot['test_source']} ({rot['n_test_samples']} samples, "
                f"{rot['n_test_voyages']} voyages; train {rot['n_train_windows']} windows)",
                "",
            ]
            lines += _table(
                ["method", "1 h", "2 h", "3 h", "4 h"], _horizon_rows(rot["table"], methods)
            )
            if rot.get("cnn_ppo_run"):
                lines += [
                    f"CNN-PPO from `{rot['cnn_ppo_run']}`. "
                    + _versus_kinematic(rot["table"], MODEL),
                    "",
                ]
                by_h: dict[int, list[str]] = {}
                for c in rot.get("comparisons", []):
                    by_h.setdefault(c["horizon_h"], []).append(c["words"])
                lines += [f"- {h} h: " + "; ".join(w) for h, w in sorted(by_h.items())] + [""]
            lines += [_versus_kinematic(rot["table"], "CNN (supervised)"), ""]
        lines += ["![cross-region](figures/cross_region.png)", ""]

    lines += [
        "## Method notes",
        "",
        "- stay-put / constant velocity / dead reckoning: `service.core.kinematics` (the service's "
        "fallbacks).",
        "- dead reckoning (current velocity): great-circle motion at the speed and course of the "
        "last 15 minutes of fixes (the reported SOG/COG where present and plausible); prior gate: "
        "13 scalars (`service.core.priors.gate_features`: two speeds, 3 h and 10 h straightness, "
        "back-test errors of the three priors from 1-3 h before the origin), one 32-unit layer, "
        "per horizon a softmax over constant velocity, that dead reckoning and stay-put, early "
        "stopping on a voyage-level validation part of the training windows "
        "(`training.baselines.prior_gate`; issue 8's floor).",
        "- Kalman CV: constant-velocity Kalman filter on local km over the 11 hourly points, "
        "two-point initialisation, white-noise-acceleration process noise tuned on the training "
        "windows (mean 1-4 h RMSE).",
        "- polynomial: least-squares polynomial in time per local-km axis; degree and span "
        "tuned on the training windows. grey GM(1,1): cubic-spline interpolation onto "
        "sub-hourly steps, positive shift, GM(1,1) per axis; span, sub-steps and shift tuned.",
        "- BP, LSTM, GCN, Transformer: one-step networks on the CNN-PPO features "
        "(`service.core.features`, the model's sidecar configuration) and targets "
        "(`service.core.features.encode_target`), MSE on scaled actions, Adam, early stopping on "
        "10 % of the training voyages, rolled out autoregressively as CNN-PPO is. BP sees the "
        "rasters; LSTM, GCN and Transformer see the same ten moves as a sequence in the same "
        "frame.",
        "- CNN (supervised): `training.model.supervised` (the run's checkpoint, the network that "
        "set "
        "delta; fitted afresh in the cross-region rotation with the run's logged network "
        "configuration and supervised settings).",
        "",
    ]
    tuned = []
    for name in ("Kalman CV", "polynomial", "grey GM(1,1)"):
        info = methods.get(name, {}).get("info", {})
        keep = {k: v for k, v in info.items() if k in ("q", "degree", "points", "sub", "shift_km")}
        if keep:
            tuned.append(f"{name} {keep}")
    if tuned:
        lines += ["Tuned on training windows: " + "; ".join(tuned) + ".", ""]
    path.write_text("\n".join(lines) + "\n")
