"""Issue 8's evaluation protocol: leave-one-region-out over the tracktable files and a time split
of the New York week, every method scored through the judged replay (what the API answers).

    python -m training.evaluation.cross_region --data var/e/dataset --root var/rotations \\
        --out reports/cnn-ppo-cross-region [--seeds 0,1,2] [--ablations a,b] [--train]
        [--train-args "--preset full"] [--model NAME=PATH.onnx ...]

Rotations (:func:`rotation_specs`): ``holdout-<file>`` trains on every voyage of the other two
files and tests on every voyage of ``<file>``; ``time-<NY file>`` trains on the New York points
before the cut (the first 80 % of the file's time span) and tests on forecasts whose origin lies
after it (history may reach back before the cut, as it would online).

For each rotation, in ``ROOT/<rotation>/`` (every step is skipped when its output exists, so
the program resumes where it stopped):

1. ``dataset/``: a prepared dataset whose ``split`` column is the rotation (:func:`split_rotation`);
   ``vts train --data ROOT/<rotation>/dataset`` trains on it as on any prepared dataset;
2. ``judged.pkl``: the judged replay (:mod:`training.evaluation.replay`) of the held-out raw
   reports: stored windows at each origin, hourly histories, lead positions and the truth;
3. the baselines, fitted on the training part only (choices on a voyage-level validation part of
   it): stay-put, constant velocity, dead reckoning from the current velocity, the Kalman filter
   and the prior gate (:mod:`training.baselines.prior_gate`), cached under ``fit-cache/``;
4. with ``--train``: ``run-s<seed>/`` and ``model-s<seed>/`` (``vts train`` then ``vts export``)
   per seed, and ``run-ablate-<name>/``, ``model-ablate-<name>/`` per ablation (seed 0);
5. every exported model found there is scored through
   :func:`service.forecasting.forecast_tracks` (the API's forecasting, fallbacks included) on the
   stored windows; ``forecasts/`` keeps every method's ``[S, 4]`` forecasts beside the truth.

The report states issue 8's bar and goal and which are met.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import hashlib
import json
import pickle
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import haversine_km
from training.evaluation.comparison import SampleSet, rmse

#: The New York file: the one with harbour craft no other file has, and the time-split rotation.
NEW_YORK = "NYHarbor_2020_12_first_week"
#: Share of the time span at the end that the time split tests on.
TIME_TEST_FRACTION = 0.2
#: Priors whose best per horizon sets the bar.
PRIOR_NAMES = ("constant velocity", "dead reckoning (current velocity)", "stay-put")
GATE = "prior gate"
MODEL = "CNN-PPO"
#: Issue 8's bar (RMSE / best prior, every horizon) per rotation kind, and its goal.
BAR_DEFAULT = 1.00
BAR_NEW_YORK_HELD_OUT = 1.15
GOAL = 0.80


def _log(message: str) -> None:
    stamp = dt.datetime.now(dt.UTC).strftime("%H:%M:%S")
    print(f"[{stamp}] {message}", flush=True)


# -- rotations ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rotation:
    """One train/test division of the data."""

    name: str
    kind: str
    """``holdout`` (leave one file out) or ``time`` (split one file in time)."""
    source: str
    """The held-out file, or the file split in time."""

    @property
    def bar(self) -> float:
        """Issue 8's bar on RMSE / best prior for this rotation."""
        if self.kind == "holdout" and self.source == NEW_YORK:
            return BAR_NEW_YORK_HELD_OUT
        return BAR_DEFAULT


def rotation_specs(sources: Sequence[str], time_source: str = NEW_YORK) -> list[Rotation]:
    """Leave-one-out for every source, then the time split of ``time_source`` (if present)."""
    out = [Rotation(f"holdout-{s}", "holdout", s) for s in sorted(sources)]
    if time_source in sources:
        out.append(Rotation(f"time-{time_source}", "time", time_source))
    return out


def time_cut_s(t_s: npt.ArrayLike, test_fraction: float = TIME_TEST_FRACTION) -> float:
    """The cut of a time split: ``t_min + (1 - test_fraction) (t_max - t_min)``."""
    t = np.asarray(t_s, np.float64)
    lo, hi = float(t.min()), float(t.max())
    return lo + (1.0 - test_fraction) * (hi - lo)


@dataclass(frozen=True)
class RotationSplit:
    """What :func:`split_rotation` returns."""

    points: pl.DataFrame
    """The rotation's per-minute points with ``split`` = train / test (a voyage the time cut
    crosses becomes two voyages, the part after the cut with a new ``voyage_idx``)."""
    voyages: pl.DataFrame
    """``voyages.parquet`` rows of those points."""
    replay_voyages: pl.DataFrame
    """The original voyages to replay for the judged samples (``split`` = test)."""
    cut_s: float | None
    """Time split: judged samples need an origin at or after this time."""


def held_out_split(source: str) -> pl.Expr:
    """The ``split`` column of a leave-one-region-out rotation: ``test`` for the rows of the
    held-out ``source`` file, ``train`` for every other."""
    return (
        pl.when(pl.col("source") == source)
        .then(pl.lit("test"))
        .otherwise(pl.lit("train"))
        .alias("split")
    )


def split_rotation(
    points: pl.DataFrame,
    voyages: pl.DataFrame,
    rotation: Rotation,
    test_fraction: float = TIME_TEST_FRACTION,
) -> RotationSplit:
    """The train/test division of ``rotation`` over a prepared dataset's points and voyages."""
    if rotation.kind == "holdout":
        split = held_out_split(rotation.source)
        pts = points.with_columns(split)
        voy = voyages.with_columns(split)
        replay = voy.filter(pl.col("split") == "test")
        return RotationSplit(pts, voy, replay, None)
    assert rotation.kind == "time", f"unknown rotation kind {rotation.kind!r}"
    pts = points.filter(pl.col("source") == rotation.source)
    cut = time_cut_s(pts.get_column("t_s").to_numpy(), test_fraction)
    after = pl.col("t_s") >= cut
    first_new = int(voyages.get_column("voyage_idx").max()) + 1  # type: ignore[arg-type]
    ids = pts.get_column("voyage_idx").unique().sort().to_list()
    renumber = {v: first_new + i for i, v in enumerate(ids)}
    pts = pts.with_columns(
        pl.when(after).then(pl.lit("test")).otherwise(pl.lit("train")).alias("split"),
        pl.when(after)
        .then(pl.col("voyage_idx").replace_strict(renumber, return_dtype=pl.Int32))
        .otherwise(pl.col("voyage_idx"))
        .alias("voyage_idx"),
        pl.when(after)
        .then(pl.col("voyage_id") + "/after-cut")
        .otherwise(pl.col("voyage_id"))
        .alias("voyage_id"),
    ).sort(["voyage_idx", "t_s"])
    voy = _voyages_of(pts, voyages)
    src = voyages.filter(pl.col("source") == rotation.source)
    replay = src.filter(pl.col("end_s") > cut).with_columns(pl.lit("test").alias("split"))
    return RotationSplit(pts, voy, replay, cut)


def _voyages_of(points: pl.DataFrame, original: pl.DataFrame) -> pl.DataFrame:
    """``voyages.parquet`` rows for ``points`` (the per-voyage extents recomputed; fix counts
    and first/last fix times taken from the original voyage and clipped to the part)."""
    per = points.group_by("voyage_idx", maintain_order=True).agg(
        pl.col("voyage_id").first(),
        pl.col("mmsi").first(),
        pl.col("source").first(),
        pl.col("split").first(),
        pl.col("t_s").min().alias("start_s"),
        pl.col("t_s").max().alias("end_s"),
        pl.len().cast(pl.Int64).alias("n_points"),
    )
    base = original.select(
        pl.col("voyage_id").alias("_orig_id"), "n_fixes", "first_fix_s", "last_fix_s"
    )
    per = per.with_columns(pl.col("voyage_id").str.replace("/after-cut", "").alias("_orig_id"))
    per = per.join(base, on="_orig_id", how="left").drop("_orig_id")
    return per.with_columns(
        pl.max_horizontal("first_fix_s", "start_s").alias("first_fix_s"),
        pl.min_horizontal("last_fix_s", "end_s").alias("last_fix_s"),
    ).select(original.columns)


def write_rotation_dataset(
    base_root: Path, rotation: Rotation, out: Path, test_fraction: float = TIME_TEST_FRACTION
) -> RotationSplit:
    """A prepared dataset in ``out`` whose split is ``rotation`` (skipped if already there)."""
    from service.core.model_card import sha256_file
    from training.data.dataset import (
        MANIFEST,
        POINTS,
        VOYAGES,
        WINDOWS_TEST,
        WINDOWS_TRAIN,
        make_windows,
    )

    points = pl.read_parquet(base_root / POINTS)
    voyages = pl.read_parquet(base_root / VOYAGES)
    split = split_rotation(points, voyages, rotation, test_fraction)
    if (out / MANIFEST).is_file():
        return split
    out.mkdir(parents=True, exist_ok=True)
    split.points.write_parquet(out / POINTS)
    split.voyages.write_parquet(out / VOYAGES)
    train = make_windows(split.points.filter(pl.col("split") == "train"))
    test = make_windows(split.points.filter(pl.col("split") == "test"))
    train.save(out / WINDOWS_TRAIN)
    test.save(out / WINDOWS_TEST)
    manifest = json.loads((base_root / MANIFEST).read_text())
    is_test = split.voyages.get_column("split") == "test"
    manifest.update(
        {
            "voyages": split.voyages.height,
            "points": split.points.height,
            "train_voyages": int((~is_test).sum()),
            "test_voyages": int(is_test.sum()),
            "train_samples": len(train),
            "test_samples": len(test),
            "rotation": {
                "name": rotation.name,
                "kind": rotation.kind,
                "source": rotation.source,
                "cut_s": split.cut_s,
                "test_fraction": test_fraction if rotation.kind == "time" else None,
                "base_dataset": str(base_root),
                "base_manifest_sha256": sha256_file(base_root / MANIFEST),
            },
            "files": {
                name: sha256_file(out / name)
                for name in (POINTS, VOYAGES, WINDOWS_TRAIN, WINDOWS_TEST)
            },
        }
    )
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return split


# -- judged samples -------------------------------------------------------------------------------
@dataclass
class Judged:
    """The judged replay of one rotation's held-out reports."""

    samples: SampleSet
    tracks: list[Any]
    """The stored window (``service.window_store.Track``) at each origin."""
    origin_t_s: npt.NDArray[np.float64]
    stats: dict[str, Any]


class _Unpickler(pickle.Unpickler):
    """Reads this module's classes also from files pickled when it ran as ``__main__``."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "__main__" and name in ("Judged",):
            module = __name__ if __name__ != "__main__" else "__main__"
        return super().find_class(module, name)


def load_judged(path: Path) -> Judged:
    """A rotation's ``judged.pkl`` (our own cache file)."""
    with path.open("rb") as fh:
        judged: Judged = _Unpickler(fh).load()
    return judged


def judged_samples(path: Path, split: RotationSplit, report_interval_s: int = 0) -> Judged:
    """The judged replay of ``split.replay_voyages`` (cached in ``path``); for a time split only
    the forecasts whose origin is at or after the cut."""
    if path.is_file():
        return load_judged(path)
    from training.data.readers import tracktable_sources
    from training.evaluation.replay import replay_samples

    files = tracktable_sources()
    rep = replay_samples(
        split.replay_voyages, files, keep_tracks=True, report_interval_s=report_interval_s
    )
    keep = np.ones(len(rep.samples), np.bool_)
    if split.cut_s is not None:
        keep = rep.origin_t_s >= split.cut_s
    idx = np.flatnonzero(keep)
    tracks = rep.tracks or []
    judged = Judged(
        samples=rep.samples.subset(idx),
        tracks=[tracks[i] for i in idx],
        origin_t_s=rep.origin_t_s[idx],
        stats={**rep.stats.to_dict(), "kept_after_cut": len(idx)},
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as fh:
        pickle.dump(judged, fh)
    tmp.replace(path)
    return judged


# -- methods --------------------------------------------------------------------------------------
#: Start offsets (min) of the baselines' training windows: a stride of 15 min.
TRAIN_OFFSETS_MIN = (0, 15, 30, 45)


def gate_name(seed: int) -> str:
    """The prior gate's row at ``seed`` (seed 0 keeps the plain name :data:`GATE`)."""
    return GATE if seed == 0 else f"{GATE} seed {seed}"


def fit_baselines(
    rot_dir: Path,
    judged: Judged,
    log: Callable[[str], None] = _log,
    gate_seeds: Sequence[int] = (0,),
) -> dict[str, dict[str, Any]]:
    """Stay-put, constant velocity, dead reckoning (current velocity), Kalman and the prior gate
    (one fit per seed of ``gate_seeds``: its initial weights and validation voyages, named by
    :func:`gate_name`) fitted on the rotation's training part;
    ``{name: {"lat", "lon", "fit_seconds", "info"}}``."""
    from training.baselines.kalman import KalmanCV
    from training.baselines.kinematic import ConstantVelocity, StayPut
    from training.baselines.prior_gate import DeadReckoningFixes, PriorGate, PriorGateConfig
    from training.data.dataset import Windows, load_dataset, make_windows
    from training.evaluation.comparison import FitCache, MethodSpec, run_method

    ds = load_dataset(rot_dir / "dataset")
    train_pts = ds.points.filter(pl.col("split") == "train")
    train = Windows.concat([make_windows(train_pts, offset_min=o) for o in TRAIN_OFFSETS_MIN])
    train_samples = SampleSet.from_windows("train", train, MAX_HORIZON_H, train_pts)
    common = ("service.core.priors", "service.core.kinematics", "service.core.geodesy")
    specs = [
        MethodSpec("stay-put", StayPut, "StayPut", fit=False),
        MethodSpec("constant velocity", ConstantVelocity, "CV", fit=False),
        MethodSpec(
            "dead reckoning (current velocity)",
            DeadReckoningFixes,
            "DRfix",
            fit=False,
            uses_leads=True,
        ),
        MethodSpec(
            "Kalman CV",
            KalmanCV,
            "KalmanCV",
            modules=(*common, "training.baselines.kalman", "training.baselines.tuning"),
        ),
    ]
    for seed in dict.fromkeys(gate_seeds):
        specs.append(
            MethodSpec(
                gate_name(seed),
                functools.partial(PriorGate, PriorGateConfig(seed=seed), gate_name(seed)),
                "PriorGate-default" if seed == 0 else f"PriorGate-seed{seed}",
                modules=(*common, "training.baselines.prior_gate"),
                uses_leads=True,
            )
        )
    cache = FitCache(rot_dir / "fit-cache")
    out: dict[str, dict[str, Any]] = {}
    for spec in specs:
        run = run_method(
            spec, train, [judged.samples], cache=cache, log=log, train_samples=train_samples
        )
        if judged.samples.name not in run.forecasts:
            continue
        lat, lon = run.forecasts[judged.samples.name]
        out[spec.name] = {
            "lat": lat,
            "lon": lon,
            "fit_seconds": run.fit_seconds,
            "info": run.info,
        }
    out["_train"] = {"windows": len(train), "samples": len(train_samples)}
    return out


def model_forecasts(model: Path, judged: Judged) -> dict[str, Any]:
    """An exported model's forecasts through :func:`service.forecasting.forecast_tracks` (the
    API's forecasting, fallbacks included) on the stored windows at every judged origin."""
    from service.forecasting import forecast_tracks
    from service.predictor import OnnxPolicy

    policy = OnnxPolicy(model, threads=1)
    start = time.perf_counter()
    answers = forecast_tracks(tracks=judged.tracks, policy=policy)
    seconds = time.perf_counter() - start
    lat = np.array([[p.lat_deg for p in a.points] for a in answers], np.float64)
    lon = np.array([[p.lon_deg for p in a.points] for a in answers], np.float64)
    for a, t in zip(answers, judged.origin_t_s, strict=True):
        assert a.origin_t_s == t, "the API's origin is the latest stored fix"
    methods: dict[str, int] = {}
    for a in answers:
        methods[str(a.method)] = methods.get(str(a.method), 0) + 1
    return {
        "lat": lat,
        "lon": lon,
        "api_methods": methods,
        "version": policy.version,
        "onnx_sha256": policy.card.onnx_sha256,
        "forecast_seconds": seconds,
    }


#: The ``vts`` command the rotations train and export with ("" = this environment's).
VTS_COMMAND: list[str] = []


def _vts() -> list[str]:
    if VTS_COMMAND:
        return list(VTS_COMMAND)
    exe = Path(sys.executable).parent / "vts"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "service.cli"]


def train_and_export(
    dataset: Path,
    run: Path,
    model: Path,
    *,
    seed: int,
    ablate: Sequence[str] = (),
    train_args: str = "",
    seed_flag: str = "--seed",
    log: Callable[[str], None] = _log,
) -> Path | None:
    """``vts train`` into ``run`` then ``vts export`` into ``model`` unless an exported model is
    already there; the ONNX path, or None when a step failed (its log is in ``run``)."""
    onnx = _find_onnx(model)
    if onnx is not None:
        return onnx
    run.mkdir(parents=True, exist_ok=True)
    if not (run / "train_log.json").is_file():
        cmd = [
            *_vts(),
            "train",
            "--data",
            str(dataset),
            "--out",
            str(run),
            *([seed_flag, str(seed)] if seed_flag else []),
            *[x for name in ablate for x in ("--ablate", name)],
            *shlex.split(train_args),
        ]
        log(f"  train: {shlex.join(cmd)}")
        start = time.perf_counter()
        with (run / "train.out").open("w") as fh:
            code = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False).returncode
        log(f"  train: exit {code} after {time.perf_counter() - start:.0f} s")
        if code != 0:
            return None
    cmd = [*_vts(), "export", "--run", str(run), "--out", str(model)]
    log(f"  export: {shlex.join(cmd)}")
    with (run / "export.out").open("w") as fh:
        code = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False).returncode
    if code != 0:
        return None
    return _find_onnx(model)


def _find_onnx(folder: Path) -> Path | None:
    found = sorted(folder.glob("*.onnx")) if folder.is_dir() else []
    return found[0] if found else None


# -- scoring --------------------------------------------------------------------------------------
def score(lat: npt.ArrayLike, lon: npt.ArrayLike, samples: SampleSet) -> list[float]:
    """Per-horizon RMSE (km) of forecasts ``[S, 4]`` against the judged truth."""
    d = haversine_km(
        np.asarray(lat, np.float64), np.asarray(lon, np.float64), samples.true_lat, samples.true_lon
    )
    assert np.all(np.isfinite(d)), "non-finite forecasts on the judged samples"
    return [float(x) for x in rmse(d)]


def best_prior(rmse_km: dict[str, list[float]]) -> tuple[list[float], list[str]]:
    """Per horizon the lowest RMSE among :data:`PRIOR_NAMES` and which prior it is."""
    values, names = [], []
    for k in range(MAX_HORIZON_H):
        name = min(PRIOR_NAMES, key=lambda n: rmse_km[n][k])
        values.append(rmse_km[name][k])
        names.append(name)
    return values, names


def verdict(
    model_ratio: Sequence[float],
    model_rmse: Sequence[float],
    gate_rmse: Sequence[float],
    bar: float,
    gate_best_rmse: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Issue 8's checks for one rotation: the bar (``ratio <= bar`` at every horizon), below
    the prior gate at every horizon (``gate_rmse``: its mean over seeds where it was fitted at
    several), and the goal (``ratio <= 0.80`` at every horizon); ``gate_best_rmse``: the gate's
    best seed per horizon, for the stricter check beside it."""
    bar_met = all(r <= bar + 1e-12 for r in model_ratio)
    below_gate = all(m < g for m, g in zip(model_rmse, gate_rmse, strict=True))
    goal_met = all(r <= GOAL + 1e-12 for r in model_ratio)
    out = {
        "bar": bar,
        "bar_met": bar_met,
        "below_prior_gate": below_gate,
        "goal": GOAL,
        "goal_met": goal_met,
    }
    if gate_best_rmse is not None:
        out["below_best_gate_seed"] = all(
            m < g for m, g in zip(model_rmse, gate_best_rmse, strict=True)
        )
    return out


def gate_summary(rmse_km: dict[str, list[float]], best: Sequence[float]) -> dict[str, Any] | None:
    """The prior gate over its seeds (the rows :func:`gate_name` names): mean, best and worst
    RMSE per horizon, and the mean's ratio to the best prior; None without a gate."""
    names = [n for n in rmse_km if n == GATE or n.startswith(f"{GATE} seed ")]
    if not names:
        return None
    arr = np.array([rmse_km[n] for n in names])
    mean = arr.mean(axis=0)
    return {
        "rows": names,
        "seeds": [0 if n == GATE else int(n.rsplit(" ", 1)[1]) for n in names],
        "rmse_km_mean": mean.tolist(),
        "rmse_km_min": arr.min(axis=0).tolist(),
        "rmse_km_max": arr.max(axis=0).tolist(),
        "ratio_mean": (mean / np.asarray(best, np.float64)).tolist(),
    }


def summarise_rotation(
    rotation: Rotation,
    judged: Judged,
    forecasts: dict[str, dict[str, Any]],
    seeds: dict[int, str],
    ablations: dict[str, str],
    extra_labels: Sequence[str] = (),
) -> dict[str, Any]:
    """Per method the RMSE and its ratio to the best prior; the CNN-PPO seeds' mean and spread;
    the ablation arms; the verdict."""
    samples = judged.samples
    rmse_km = {name: score(f["lat"], f["lon"], samples) for name, f in forecasts.items()}
    best, best_names = best_prior(rmse_km)
    ratio = {name: [v / b for v, b in zip(r, best, strict=True)] for name, r in rmse_km.items()}
    out: dict[str, Any] = {
        "rotation": rotation.name,
        "kind": rotation.kind,
        "source": rotation.source,
        "n_samples": len(samples),
        "n_voyages": len(np.unique(samples.groups)),
        "replay": judged.stats,
        "rmse_km": rmse_km,
        "ratio_to_best_prior": ratio,
        "best_prior_km": best,
        "best_prior_name": best_names,
        "info": {
            n: {k: v for k, v in f.items() if k not in ("lat", "lon")} for n, f in forecasts.items()
        },
    }
    seed_rows = [rmse_km[name] for name in seeds.values() if name in rmse_km]
    if seed_rows:
        arr = np.array(seed_rows)
        mean = arr.mean(axis=0)
        out["cnn_ppo"] = {
            "seeds": sorted(seeds),
            "rmse_km_mean": mean.tolist(),
            "rmse_km_sd": arr.std(axis=0, ddof=1).tolist() if len(arr) > 1 else None,
            "rmse_km_min": arr.min(axis=0).tolist(),
            "rmse_km_max": arr.max(axis=0).tolist(),
            "ratio_mean": (mean / np.array(best)).tolist(),
            "ratio_worst_seed": (arr.max(axis=0) / np.array(best)).tolist(),
        }
    gate = gate_summary(rmse_km, best)
    if gate is not None:
        out["prior_gate"] = gate
    if seed_rows and gate is not None:
        cp = out["cnn_ppo"]
        for key, ratio_key, rmse_key in (
            ("verdict", "ratio_mean", "rmse_km_mean"),
            ("verdict_worst_seed", "ratio_worst_seed", "rmse_km_max"),
        ):
            out[key] = verdict(
                cp[ratio_key], cp[rmse_key], gate["rmse_km_mean"], rotation.bar, gate["rmse_km_min"]
            )
    out["versus"] = _versus(samples, forecasts, [*seeds.values(), *extra_labels], best_names)
    out["extra_verdicts"] = {
        label: verdict(
            ratio[label], rmse_km[label], gate["rmse_km_mean"], rotation.bar, gate["rmse_km_min"]
        )
        for label in extra_labels
        if label in rmse_km and gate is not None
    }
    if gate is not None:
        out["prior_gate_verdict"] = verdict(
            gate["ratio_mean"], gate["rmse_km_mean"], gate["rmse_km_mean"], rotation.bar
        )
    out["ablations"] = {arm: name for arm, name in ablations.items() if name in rmse_km}
    return out


def _versus(
    samples: SampleSet,
    forecasts: dict[str, dict[str, Any]],
    models: Sequence[str],
    best_names: Sequence[str],
) -> dict[str, Any]:
    """Per model, RMSE minus the prior gate's and minus the best prior's (per horizon) with a 95 %
    cluster-bootstrap interval over voyages (negative: the model is better)."""
    from training.evaluation.comparison import bootstrap_rmse_difference

    def dist(name: str) -> npt.NDArray[np.float64]:
        f = forecasts[name]
        return haversine_km(f["lat"], f["lon"], samples.true_lat, samples.true_lon)

    out: dict[str, Any] = {}
    best = np.stack([dist(n)[:, k] for k, n in enumerate(best_names)], axis=1)
    for model in models:
        if model not in forecasts:
            continue
        row: dict[str, Any] = {}
        others = {"best prior": best}
        if GATE in forecasts:
            others[GATE] = dist(GATE)
        for other, d_other in others.items():
            diff, lo, hi = bootstrap_rmse_difference(dist(model), d_other, samples.groups)
            row[other] = {
                "diff_km": diff.tolist(),
                "ci95_low_km": lo.tolist(),
                "ci95_high_km": hi.tolist(),
            }
        out[model] = row
    return out


def _forecast_cache(path: Path, key: str, make: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``make()`` stored as ``path`` (npz of lat/lon plus JSON info) under ``key``."""
    meta = path.with_suffix(".json")
    if path.is_file() and meta.is_file():
        info = json.loads(meta.read_text())
        if info.get("_key") == key:
            with np.load(path) as z:
                return {**info, "lat": z["lat"], "lon": z["lon"]}
    got = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, lat=got["lat"], lon=got["lon"])
    from training.commands.train import json_ready

    info = {k: v for k, v in got.items() if k not in ("lat", "lon")}
    meta.write_text(json.dumps(json_ready({**info, "_key": key}), indent=1) + "\n")
    return got


def cached_model_forecasts(
    rot_dir: Path, label: str, onnx: Path, judged: Judged, judged_key: str
) -> dict[str, Any]:
    """:func:`model_forecasts` of one model file, cached under ``rot_dir/forecasts`` by the
    file's sha256 and ``judged_key`` (the judged samples' fingerprint)."""
    key = hashlib.sha256(onnx.read_bytes()).hexdigest()[:16] + judged_key
    return _forecast_cache(
        rot_dir / "forecasts" / f"{_slug(label)}.npz",
        key,
        functools.partial(model_forecasts, onnx, judged),
    )


def evaluate_rotation(
    rotation: Rotation,
    base: Path,
    root: Path,
    *,
    seeds: Sequence[int],
    ablations: Sequence[str],
    train: bool,
    train_args: str,
    extra_models: dict[str, Path],
    test_fraction: float = TIME_TEST_FRACTION,
    seed_flag: str = "--seed",
    report_interval_s: int = 0,
    gate_seeds: Sequence[int] = (0,),
) -> dict[str, Any]:
    """Everything for one rotation (resumable); its summary. ``report_interval_s``: the judged
    replay feeds one raw report per that many seconds (0: every report; a root holds one);
    ``gate_seeds``: the prior gate's seeds (:func:`fit_baselines`)."""
    rot_dir = root / rotation.name
    _log(f"rotation {rotation.name}")
    split = write_rotation_dataset(base, rotation, rot_dir / "dataset", test_fraction)
    judged = judged_samples(rot_dir / "judged.pkl", split, report_interval_s)
    _log(f"  judged: {len(judged.samples)} samples from {judged.stats.get('voyages')} voyages")
    fitted = fit_baselines(rot_dir, judged, gate_seeds=gate_seeds)
    train_info = fitted.pop("_train")
    forecasts: dict[str, dict[str, Any]] = {}
    judged_key = judged.samples.fingerprint()[:16]
    for name, f in fitted.items():
        forecasts[name] = f
        np.savez(rot_dir / f"forecasts-{_slug(name)}.npz", lat=f["lat"], lon=f["lon"])
    seeds_done: dict[int, str] = {}
    ablations_done: dict[str, str] = {}
    arms: list[tuple[str, Path, Path, int, tuple[str, ...]]] = []
    for seed in seeds:
        arms.append(
            (f"{MODEL} seed {seed}", rot_dir / f"run-s{seed}", rot_dir / f"model-s{seed}", seed, ())
        )
    for arm in ablations:
        names = tuple(a for a in arm.split("+") if a)
        arms.append(
            (
                f"{MODEL} without {arm}",
                rot_dir / f"run-ablate-{_slug(arm)}",
                rot_dir / f"model-ablate-{_slug(arm)}",
                seeds[0] if seeds else 0,
                names,
            )
        )
    for label, run, model_dir, seed, ablate in arms:
        onnx = (
            train_and_export(
                rot_dir / "dataset",
                run,
                model_dir,
                seed=seed,
                ablate=ablate,
                train_args=train_args,
                seed_flag=seed_flag,
            )
            if train
            else _find_onnx(model_dir)
        )
        if onnx is None:
            continue
        forecasts[label] = cached_model_forecasts(rot_dir, label, onnx, judged, judged_key)
        if ablate:
            ablations_done["+".join(ablate)] = label
        else:
            seeds_done[seed] = label
    for label, template in extra_models.items():
        onnx = Path(str(template).replace("{rotation}", rotation.name))
        if not onnx.is_file():
            _log(f"  {label}: no model at {onnx}")
            continue
        forecasts[label] = cached_model_forecasts(rot_dir, label, onnx, judged, judged_key)
    summary = summarise_rotation(
        rotation, judged, forecasts, seeds_done, ablations_done, list(extra_models)
    )
    summary["train"] = train_info
    summary["extra_models"] = {k: str(v) for k, v in extra_models.items()}
    return summary


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


# -- report ---------------------------------------------------------------------------------------
def _cells(values: Sequence[float] | None, fmt: str = "{:.2f}") -> str:
    return " / ".join(fmt.format(v) for v in values) if values else "n/a"


def _yes(flag: bool | None) -> str:
    return "n/a" if flag is None else ("**yes**" if flag else "**no**")


def ablation_table(rotation: dict[str, Any], note: str = "seed 0") -> dict[str, Any] | None:
    """A rotation summary's ablation arms against its seed-0 model, or None without them."""
    if not rotation.get("ablations") or not rotation.get("cnn_ppo"):
        return None
    reference = f"{MODEL} seed {rotation['cnn_ppo']['seeds'][0]}"
    if reference not in rotation["rmse_km"]:
        return None
    return {
        "note": note,
        "reference": reference,
        "reference_rmse_km": rotation["rmse_km"][reference],
        "arms": {arm: rotation["rmse_km"][label] for arm, label in rotation["ablations"].items()},
    }


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report as Markdown."""
    lines = [
        "# CNN-PPO out of region and in time: issue 8's evaluation protocol",
        "",
        f"Command: `{doc['command']}` (code revision {doc['code_revision']}, {doc['created_at']}).",
        "",
        "Rotations: leave-one-region-out over the three tracktable files (train on every voyage "
        "of the other two, test on every voyage of the held-out file) and a time split of the "
        "New York week (train on its points before the cut at "
        f"{int(100 * (1 - TIME_TEST_FRACTION))} % of the file's time span, test on forecasts "
        "whose origin lies after it). Every method "
        'is scored on the judged replay of the held-out raw reports (DESIGN, "How forecasts are '
        "judged\": reports replayed into the service's window store, a forecast on the hourly "
        "grid wherever the cleaned track is continuous over the previous 10 h and the next 4 h); "
        "the CNN-PPO through `service.forecasting.forecast_tracks`, i.e. what the API answers "
        "(fallbacks included). RMSE in km at 1 / 2 / 3 / 4 h; *ratio* = RMSE / the best of "
        "constant velocity, dead reckoning from the current velocity (the last 15 minutes of "
        "fixes; tracktable has no SOG/COG) and stay-put at that horizon. Baselines and every "
        "choice (the gate's early stopping, Kalman's noise) are fitted on the training part "
        "only, with a voyage-level validation part of it; the test part is never used for a "
        "choice.",
        "",
        "**Bar (issue 8):** at every horizon ratio <= 1.00 on the US-coastal and Virginia Beach "
        "rotations and the New York time split, <= 1.15 with New York held out, and RMSE below "
        "the prior gate trained on the same data on every rotation. **Goal:** ratio <= 0.80 "
        "everywhere. Both learnt methods vary with their seed (initial weights and validation "
        "voyages), so the gate is fitted at the CNN-PPO's seeds and their means are compared; "
        "*below its best seed* is the stricter check against the gate's best seed at each "
        "horizon.",
        "",
    ]
    lines += ["## Verdict", ""]
    status = doc.get("model_status", "")
    if status:
        lines += [status, ""]
    lines += [
        "| rotation | samples | CNN-PPO ratio (mean of seeds) | bar | bar met | below prior gate "
        "(mean of seeds) | below its best seed | goal (0.80) met | prior gate ratio (mean of "
        "seeds) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in doc["rotations"]:
        v = r.get("verdict", {})
        cp = r.get("cnn_ppo", {})
        gate = r.get("prior_gate") or {}
        lines.append(
            f"| {r['rotation']} | {r['n_samples']} | {_cells(cp.get('ratio_mean'))} "
            f"| {r['bar'] if 'bar' in r else v.get('bar')} | {_yes(v.get('bar_met'))} "
            f"| {_yes(v.get('below_prior_gate'))} | {_yes(v.get('below_best_gate_seed'))} "
            f"| {_yes(v.get('goal_met'))} "
            f"| {_cells(gate.get('ratio_mean', r['ratio_to_best_prior'].get(GATE)))} |"
        )
    extra_rows = [
        (r, label, v) for r in doc["rotations"] for label, v in r.get("extra_verdicts", {}).items()
    ]
    if extra_rows:
        lines += [
            "",
            "| rotation | model | ratio | bar met | below prior gate (mean of seeds) "
            "| below its best seed | goal (0.80) met |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r, label, v in extra_rows:
            lines.append(
                f"| {r['rotation']} | {label} | {_cells(r['ratio_to_best_prior'][label])} "
                f"| {_yes(v['bar_met'])} | {_yes(v['below_prior_gate'])} "
                f"| {_yes(v.get('below_best_gate_seed'))} | {_yes(v['goal_met'])} |"
            )
    lines += [""]
    for r in doc["rotations"]:
        lines += [
            f"## {r['rotation']}",
            "",
            f"{r['n_samples']} judged forecasts from {r['n_voyages']} voyages; trained on "
            f"{r['train']['windows']} windows (stride 15 min) of the training part. Best prior "
            f"per horizon: {', '.join(r['best_prior_name'])}.",
            "",
            "| method | RMSE km 1 / 2 / 3 / 4 h | ratio to best prior |",
            "| --- | --- | --- |",
        ]
        for name, values in r["rmse_km"].items():
            lines.append(
                f"| {name} | {_cells(values)} | {_cells(r['ratio_to_best_prior'][name])} |"
            )
        cp = r.get("cnn_ppo")
        if cp:
            sd = cp.get("rmse_km_sd")
            lines += [
                "",
                f"CNN-PPO over seeds {cp['seeds']}: mean {_cells(cp['rmse_km_mean'])} km, "
                f"sd {_cells(sd) if sd else 'n/a (one seed)'}, range "
                f"{_cells(cp['rmse_km_min'])} to {_cells(cp['rmse_km_max'])}; worst seed's "
                f"ratio {_cells(cp['ratio_worst_seed'])}.",
            ]
        gate = r.get("prior_gate")
        if gate:
            lines += [
                "",
                f"Prior gate over seeds {gate['seeds']} (the row `{GATE}` is seed 0, and the "
                f"differences below are against it): mean "
                f"{_cells(gate['rmse_km_mean'])} km (ratio {_cells(gate['ratio_mean'])}), range "
                f"{_cells(gate['rmse_km_min'])} to {_cells(gate['rmse_km_max'])}.",
            ]
        for model, row in r.get("versus", {}).items():
            parts = []
            for other, d in row.items():
                cells = " / ".join(
                    f"{a:+.2f} [{lo:+.2f}, {hi:+.2f}]"
                    for a, lo, hi in zip(
                        d["diff_km"], d["ci95_low_km"], d["ci95_high_km"], strict=True
                    )
                )
                parts.append(f"vs {other}: {cells}")
            lines += ["", f"{model}, RMSE difference km (95 % CI over voyages) " + "; ".join(parts)]
        table = r.get("ablation_table") or ablation_table(r)
        if table:
            lines += [
                "",
                f"Ablation ({table['note']}; the named input removed in training and "
                f"forecasting); RMSE change against `{table['reference']}` "
                f"({_cells(table['reference_rmse_km'])} km; positive: the input helps):",
                "",
                "| without | RMSE km 1 / 2 / 3 / 4 h | change km |",
                "| --- | --- | --- |",
            ]
            main = table["reference_rmse_km"]
            for arm, vals in table["arms"].items():
                diff = [a - b for a, b in zip(vals, main, strict=True)]
                lines.append(f"| {arm} | {_cells(vals)} | {_cells(diff, '{:+.2f}')} |")
        lines += [""]
    if doc.get("conclusion"):
        lines += ["## What this says", "", doc["conclusion"], ""]
    path.write_text("\n".join(lines))


def dataset_sources(data: Path) -> list[str]:
    """The source files of a prepared dataset's points, sorted."""
    return sorted(
        pl.read_parquet(data / "points.parquet", columns=["source"])
        .get_column("source")
        .unique()
        .to_list()
    )


def report_head(module: str, argv: Sequence[str] | None) -> dict[str, Any]:
    """The fields every study report starts with: when, the command that wrote it, the code."""
    from training.provenance import code_revision

    return {
        "created_at": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": f"python -m {module} "
        + shlex.join(list(argv) if argv is not None else sys.argv[1:]),
        "code_revision": code_revision(),
    }


def write_report(
    doc: dict[str, Any], out: Path, write_md: Callable[[dict[str, Any], Path], None]
) -> None:
    """``OUT.json`` and ``OUT.md`` (by ``write_md``) of a study report; the markdown printed."""
    from training.commands.train import json_ready

    ready = json_ready(doc)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(ready, indent=1) + "\n")
    write_md(ready, out.with_suffix(".md"))
    print(out.with_suffix(".md").read_text())


def main(argv: Sequence[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/e/dataset"), help="base dataset")
    parser.add_argument("--root", type=Path, default=Path("var/rotations"))
    parser.add_argument("--out", type=Path, default=Path("reports/cnn-ppo-cross-region"))
    parser.add_argument("--seeds", default="0,1,2", help="CNN-PPO seeds per rotation")
    parser.add_argument(
        "--ablations", default="", help="comma-separated inputs to ablate ('a+b' removes both)"
    )
    parser.add_argument("--train", action="store_true", help="train and export missing models")
    parser.add_argument("--train-args", default="", help="extra arguments of vts train")
    parser.add_argument(
        "--vts",
        default="",
        help="command that runs vts for training/export (default: this environment's vts)",
    )
    parser.add_argument(
        "--seed-flag", default="--seed", help="vts train's seed option ('' to pass none)"
    )
    parser.add_argument(
        "--model",
        action="append",
        default=[],
        help="NAME=PATH.onnx: also score this exported model on every rotation ({rotation} in "
        "PATH is replaced by the rotation's name)",
    )
    parser.add_argument(
        "--gate-seeds",
        default=None,
        help="the prior gate's seeds (default: those of --seeds, or 0 without any); the verdict "
        "compares the CNN-PPO's mean over its seeds with the gate's mean over these",
    )
    parser.add_argument("--rotations", default="", help="comma-separated subset of rotations")
    parser.add_argument("--test-fraction", type=float, default=TIME_TEST_FRACTION)
    parser.add_argument(
        "--report-interval-s",
        type=int,
        default=0,
        help="judged replay of one raw report per this many seconds (0: every report); use a "
        "root of its own",
    )
    parser.add_argument("--conclusion", default="", help="text of the report's last section")
    parser.add_argument(
        "--ablation-doc",
        type=Path,
        default=None,
        help="JSON of an earlier run (e.g. at another budget) whose ablation tables to include",
    )
    parser.add_argument("--ablation-note", default="seed 0", help="what that run's models are")
    parser.add_argument("--model-status", default="", help="a line on what the CNN-PPO rows are")
    args = parser.parse_args(argv)
    VTS_COMMAND[:] = shlex.split(args.vts)

    sources = dataset_sources(args.data)
    rotations = rotation_specs(sources)
    if args.rotations:
        wanted = set(args.rotations.split(","))
        rotations = [r for r in rotations if r.name in wanted]
    seeds = [int(s) for s in args.seeds.split(",") if s != ""]
    gate_seeds = (
        [int(s) for s in args.gate_seeds.split(",") if s != ""]
        if args.gate_seeds is not None
        else seeds
    ) or [0]
    ablations = [a for a in args.ablations.split(",") if a]
    extra = {}
    for item in args.model:
        name, _, p = item.partition("=")
        extra[name] = Path(p)
    summaries = []
    for rotation in rotations:
        summary = evaluate_rotation(
            rotation,
            args.data,
            args.root,
            seeds=seeds,
            ablations=ablations,
            train=args.train,
            train_args=args.train_args,
            extra_models=extra,
            test_fraction=args.test_fraction,
            seed_flag=args.seed_flag,
            report_interval_s=args.report_interval_s,
            gate_seeds=gate_seeds,
        )
        summary["bar"] = rotation.bar
        summaries.append(summary)
        _log(
            f"  {rotation.name}: "
            + "; ".join(f"{n} {_cells(v)}" for n, v in summary["ratio_to_best_prior"].items())
        )
    if args.ablation_doc is not None:
        other = {r["rotation"]: r for r in json.loads(args.ablation_doc.read_text())["rotations"]}
        for summary in summaries:
            if summary["rotation"] in other:
                summary["ablation_table"] = ablation_table(
                    other[summary["rotation"]], args.ablation_note
                )
    doc = {
        **report_head("training.evaluation.cross_region", argv),
        "bar": {
            "default": BAR_DEFAULT,
            "new_york_held_out": BAR_NEW_YORK_HELD_OUT,
            "goal": GOAL,
            "also": "CNN-PPO RMSE below the prior gate at every horizon on every rotation",
        },
        "model_status": args.model_status,
        "rotations": summaries,
        "conclusion": args.conclusion,
    }
    write_report(doc, args.out, write_markdown)


if __name__ == "__main__":
    # Run the imported module's main, so that pickled caches name its classes, not __main__'s.
    from training.evaluation.cross_region import main as _main

    _main()
