"""Does the ensemble members' disagreement tell ``radius90_km`` more than the vessel's own reach?

    python benchmarks/bench_member_spread.py --data var/dataset --rotations var/rot \\
        --seeds 0,3,6 --out reports/member-spread

Issue 11's one miss is the US coast held out at 3-4 h (seed 0): its forecasts err more than the
normalised radius's evidence (``reach_straight``, :func:`service.core.uncertainty.evidence_km`)
predicts from the other two files. A seed ensemble's members disagree more on states unlike
their training data, so their spread is a candidate for the radius's scale.

For each leave-one-region-out rotation model (``ROTATIONS/holdout-<file>/model-sS``, built by
``training.evaluation.cross_region --train``), the forecasts are the service's own
(:func:`service.forecasting.forecast_tracks`), and at every rollout step the members' moves are
read from the same inputs (the members loaded back from the graph,
:func:`training.model.ensemble.load_onnx_members`; their per-coordinate median is checked
against the graph's move). The step's *spread* is the RMS distance of the members' moves from
their median (km); the spread at horizon ``k`` is the sum over steps 1..k. Each variant's scale
``s_k`` is fitted as the service's normalised radius is (``radius = q_k x s_k``, ``q_k`` the
finite-sample conformal quantile of error / ``s_k`` at 90 %) on the rotation model's own
calibration windows (its validation voyages of the other two files,
:func:`training.evaluation.calibration.run_validation_windows`, as
``training.evaluation.calibration_report`` fits them), and scored on the judged replay of the
held-out file (:func:`training.evaluation.replay.replay_samples`), every radius made
non-decreasing in the horizon and capped at the 30 kn bound as served:

- ``reach_straight``: ``0.5 km + reach_straight_k`` (the shipped scale; this row must repeat
  ``reports/calibration.md``'s coverage on the same models);
- ``+ C x spread``: ``0.5 km + reach_straight_k + C x spread_k`` for C in ``--weights``;
- ``spread only``: ``0.5 km + spread_k``;
- ``q non-decreasing``: the shipped scale with each ``q_k`` raised to the largest of
  ``q_1..q_k`` (the error per km of reach should not shrink with the horizon).

Coverage counts the model's forecasts (fallbacks, which have no members, are left out and
counted). Bar: 85-95 % at every horizon; the report counts the rotation x seed x horizon cells
within it per variant, and the mean radius (sharper is better at the same coverage).
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.ais import MAX_HORIZON_H  # noqa: E402
from service.core.uncertainty import (  # noqa: E402
    SCALE_FLOOR_KM,
    conformal_quantile,
    conservative_radius_km,
    situation_of,
)

BAR = (0.85, 0.95)
FILES = (
    "NYHarbor_2020_12_first_week",
    "US_coastal_2020_06_30",
    "VirginiaBeach_2020_06_04_to_06_filtered",
)


def step_spread_km(moves: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
    """``[B]`` RMS distance (km) of ``K`` members' moves ``[K, B, 2]`` from their per-coordinate
    median."""
    m = np.asarray(moves, np.float64)
    med = np.median(m, axis=0)
    return np.asarray(np.sqrt(np.mean(np.sum((m - med) ** 2, axis=-1), axis=0)), np.float64)


class SpreadRecorder:
    """A gated policy's ``act`` that also records the members' spread at every call.

    ``served`` is the model's own ``act`` (the ONNX graph); ``members`` maps the same inputs to
    ``[K, B, 2]`` member moves. Each call appends ``[B]`` spreads; :meth:`take` returns them as
    ``[B, steps]``."""

    def __init__(
        self,
        served: Callable[..., npt.NDArray[np.float32]],
        members: Callable[..., npt.NDArray[np.floating]],
    ) -> None:
        self.served = served
        self.members = members
        self.steps: list[npt.NDArray[np.float64]] = []
        self.worst_median_gap_km = 0.0

    def __call__(
        self,
        maps: npt.NDArray[np.float32],
        state: npt.NDArray[np.float32],
        priors: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        out = self.served(maps, state, priors)
        moves = self.members(maps, state, priors)
        gap = np.abs(np.median(moves, axis=0) - out)
        self.worst_median_gap_km = max(self.worst_median_gap_km, float(gap.max(initial=0.0)))
        self.steps.append(step_spread_km(moves))
        return out

    def take(self) -> npt.NDArray[np.float64]:
        """``[B, steps]`` the spreads recorded since the last take."""
        out = np.stack(self.steps, axis=1) if self.steps else np.zeros((0, 0))
        self.steps = []
        return out


def fit_and_score(
    cal_err: npt.NDArray[np.float64],
    cal_scale: npt.NDArray[np.float64],
    test_err: npt.NDArray[np.float64],
    test_scale: npt.NDArray[np.float64],
    test_bound: npt.NDArray[np.float64],
    *,
    monotone_q: bool = False,
) -> dict[str, list[float]]:
    """Fit ``q_k`` of error / scale on the calibration rows ``[S, H]`` and score ``q_k x scale``
    on the test rows (at most ``test_bound``, then non-decreasing in the horizon, as served):
    coverage, mean radius and the ``q_k``."""
    h = cal_err.shape[1]
    q = []
    for k in range(h):
        ok = np.isfinite(cal_err[:, k]) & np.isfinite(cal_scale[:, k])
        value = conformal_quantile(cal_err[ok, k] / cal_scale[ok, k])
        q.append(float("nan") if value is None else value)
    qs = np.asarray(q)
    if monotone_q:
        qs = np.maximum.accumulate(qs)
    # As service.core.uncertainty.radius90_km serves it: capped, then non-decreasing.
    radius = np.maximum.accumulate(np.minimum(qs[None, :] * test_scale, test_bound), axis=1)
    covered = test_err <= radius
    return {
        "coverage": [float(np.mean(covered[:, k])) for k in range(h)],
        "mean_radius_km": [float(np.mean(radius[:, k])) for k in range(h)],
        "quantile": [float(x) for x in qs],
    }


def variants(weights: list[float]) -> list[tuple[str, Callable[..., Any], bool]]:
    """(label, scale of (reach_straight [S, H], spread [S, H]), monotone q) of every variant."""
    out: list[tuple[str, Callable[..., Any], bool]] = [
        ("reach_straight (shipped)", lambda ev, sp: SCALE_FLOOR_KM + ev, False)
    ]
    for c in weights:
        out.append((f"+ {c:g} x spread", lambda ev, sp, c=c: SCALE_FLOOR_KM + ev + c * sp, False))
    out.append(("spread only", lambda ev, sp: SCALE_FLOOR_KM + sp, False))
    out.append(("q non-decreasing", lambda ev, sp: SCALE_FLOOR_KM + ev, True))
    return out


def run_rotation(data: Path, rotations: Path, source: str, seed: int) -> dict[str, Any] | None:
    """Calibration and test errors, evidence and spreads of one rotation model (None: absent)."""
    import torch

    from service.core.geodesy import haversine_km
    from service.core.state import INPUT_NAMES, PRIOR_NAMES
    from service.forecasting import forecast_tracks
    from service.predictor import OnnxPolicy
    from training.data.dataset import load_dataset
    from training.data.readers import tracktable_sources
    from training.evaluation.calibration import (
        run_validation_windows,
        window_errors_km,
        window_tracks,
    )
    from training.evaluation.cross_region import held_out_split
    from training.evaluation.replay import replay_samples
    from training.model.ensemble import EnsembleActor, load_onnx_members

    path = rotations / f"holdout-{source}" / f"model-s{seed}" / "cnn_ppo_actor.onnx"
    if not path.is_file():
        return None
    policy = OnnxPolicy(path)
    spec = policy.state_input
    if (
        spec is None
        or tuple(c.name for c in spec.columns) != INPUT_NAMES
        or tuple(spec.priors) != PRIOR_NAMES
    ):
        raise SystemExit(f"{path}: not a gated model reading every state column and prior")
    members, _ = load_onnx_members(path)
    if len(members) < 2:
        raise SystemExit(f"{path}: one member, no spread")
    ensemble = EnsembleActor(members).eval()

    def member_moves(*inputs: npt.NDArray[np.float32]) -> npt.NDArray[np.floating]:
        with torch.no_grad():
            return ensemble.member_moves(*(torch.from_numpy(np.asarray(a)) for a in inputs)).numpy()

    recorder = SpreadRecorder(policy.act, member_moves)
    policy.act = recorder  # type: ignore[method-assign,assignment]

    def forecast(tracks: list[Any]) -> tuple[Any, npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
        answers = forecast_tracks(tracks=tracks, policy=policy, horizon_h=MAX_HORIZON_H)
        model = np.array([a.method.value == "cnn-ppo" for a in answers])
        spread = recorder.take()
        assert spread.shape[0] == int(model.sum()), "one model batch per forecast call"
        return answers, model, np.cumsum(spread, axis=1)

    def points(answers: list[Any], name: str) -> npt.NDArray[np.float64]:
        return np.array([[getattr(p, name) for p in a.points] for a in answers], np.float64)

    training = policy.card.training
    root = Path(str(training["dataset"]["root"]))
    cal_ds = load_dataset(root)
    windows = run_validation_windows(root, training)
    answers, model, cal_spread = forecast(window_tracks(windows, cal_ds.points))
    assert model.all(), "calibration windows got fallbacks"
    cal_err = window_errors_km(windows, points(answers, "lat_deg"), points(answers, "lon_deg"))
    hist = np.full(len(windows), 10.0)
    n_hist = windows.lat.shape[1] - MAX_HORIZON_H
    cal_sit = situation_of(windows.lat[:, :n_hist], windows.lon[:, :n_hist], hist, windows.sog_kn)
    cal_ev = cal_sit.evidence_for("reach_straight")

    ds = load_dataset(data)
    voyages = ds.voyages.with_columns(held_out_split(source))
    rep = replay_samples(voyages, tracktable_sources(), split="test", keep_tracks=True)
    answers, model, test_spread = forecast(rep.tracks or [])
    s = rep.samples
    lat, lon = points(answers, "lat_deg"), points(answers, "lon_deg")
    test_err = haversine_km(lat, lon, s.true_lat, s.true_lon)[model]
    history = np.array([a.history_h for a in answers], np.float64)
    test_sit = situation_of(s.hist_lat[model], s.hist_lon[model], history[model])
    bound = conservative_radius_km(
        lat[model], lon[model], s.hist_lat[model, -1], s.hist_lon[model, -1]
    )
    return {
        "model": str(path),
        "model_version": policy.version,
        "calibration_windows": len(windows),
        "test_forecasts": int(model.size),
        "test_fallbacks_left_out": int((~model).sum()),
        "worst_member_median_gap_km": recorder.worst_median_gap_km,
        "mean_spread_km": {
            "calibration": np.mean(cal_spread, axis=0).tolist(),
            "test": np.mean(test_spread, axis=0).tolist(),
        },
        "_arrays": (cal_err, cal_ev, cal_spread, test_err, test_sit.evidence_for("reach_straight"),
                    test_spread, bound),
    }  # fmt: skip


def _pct(values: list[float]) -> str:
    return " / ".join(f"{100 * v:.1f} %" for v in values)


def _km(values: list[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO / "var" / "dataset")
    parser.add_argument("--rotations", type=Path, default=REPO / "var" / "rot")
    parser.add_argument("--seeds", default="0,3,6")
    parser.add_argument("--files", default=",".join(FILES), help="held-out files")
    parser.add_argument("--weights", default="1,3,10", help="spread weights C")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "member-spread")
    args = parser.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",")]
    weights = [float(x) for x in args.weights.split(",")]
    started = time.time()
    runs: list[dict[str, Any]] = []
    for source in args.files.split(","):
        for seed in seeds:
            got = run_rotation(args.data, args.rotations, source, seed)
            if got is None:
                print(f"{source} seed {seed}: no rotation model, skipped", flush=True)
                continue
            cal_err, cal_ev, cal_sp, test_err, test_ev, test_sp, bound = got.pop("_arrays")
            got["variants"] = {
                label: fit_and_score(
                    cal_err, scale(cal_ev, cal_sp), test_err, scale(test_ev, test_sp), bound,
                    monotone_q=mono,
                )
                for label, scale, mono in variants(weights)
            }  # fmt: skip
            runs.append({"held_out": source, "seed": seed, **got})
            print(f"{source} seed {seed}: done", flush=True)
    labels = [label for label, _, _ in variants(weights)]
    lo, hi = BAR
    within = {
        label: sum(lo <= c <= hi for r in runs for c in r["variants"][label]["coverage"])
        for label in labels
    }
    cells = len(runs) * MAX_HORIZON_H
    mean_radius = {
        label: float(np.mean([r["variants"][label]["mean_radius_km"] for r in runs]))
        for label in labels
    }
    doc = {
        "command": "python benchmarks/bench_member_spread.py " + shlex.join(sys.argv[1:]),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "seconds": round(time.time() - started, 1),
        "machine": platform.platform(),
        "bar": list(BAR),
        "within_bar": within,
        "cells": cells,
        "mean_radius_km": mean_radius,
        "runs": runs,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "member-spread.json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [
        "# The ensemble members' spread in the scale of `radius90_km` (issue 11)",
        "",
        f"Measured {doc['measured_at']} with `{doc['command']}` ({doc['seconds']} s; what each "
        "variant is: the program's docstring). Coverage of the model's forecasts on the judged "
        "replay of each held-out file, the radius fitted on the rotation model's own "
        "calibration windows; bar 85-95 % at every horizon.",
        "",
        "| variant | cells within the bar | mean radius km (all cells) |",
        "| --- | --- | --- |",
    ]
    lines += [
        f"| {label} | {within[label]} of {cells} | {mean_radius[label]:.1f} |" for label in labels
    ]
    lines += [
        "",
        "| held out | seed | forecasts | variant | coverage 1-4 h | mean radius km | q_k |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in runs:
        for label in labels:
            v = r["variants"][label]
            lines.append(
                f"| {r['held_out']} | {r['seed']} | {r['test_forecasts']} | {label} | "
                f"{_pct(v['coverage'])} | {_km(v['mean_radius_km'])} | "
                f"{' / '.join(f'{q:.2f}' for q in v['quantile'])} |"
            )
    lines += ["", "Mean spread (km, cumulative over the steps) on calibration -> test windows:", ""]
    for r in runs:
        sp = r["mean_spread_km"]
        lines.append(
            f"- {r['held_out']} seed {r['seed']}: {_km(sp['calibration'])} -> {_km(sp['test'])}"
            f" (members' median vs the graph's move: within {r['worst_member_median_gap_km']:.1e}"
            " km)"
        )
    (args.out / "member-spread.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
