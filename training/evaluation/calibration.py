"""Calibration of ``radius90_km``: split-conformal radii from validation residuals.

    python -m training.evaluation.calibration --data var/dataset --model models/cnn_ppo_actor.onnx

:func:`calibrate` is the one function: given a forecaster (windows -> forecasts ``[S, H]``,
normally :func:`service_forecaster`, the service's own :func:`service.forecasting.forecast_tracks`
and therefore its rollout) and calibration windows the model never fitted, it returns the
:class:`service.core.uncertainty.RadiusCalibration` table the sidecar carries: per method (the
model's and every kinematic fallback that can be computed on the windows), horizon and situation
cell (speed x constant-velocity back-test, :func:`service.core.uncertainty.situation_of`), the
finite-sample conformal quantile of the haversine errors, and (sidecar format 2) per method the
normalised radius :func:`normalised_fit`: the conformal quantile per horizon of error / scale,
the scale being a floor plus the vessel's own evidence (:func:`service.core.uncertainty.
evidence_km`; ``reach`` by default, or the sharpest of several candidates on these windows).
``vts export`` calls it on the run's validation windows (:func:`run_validation_windows`); the
command line above recalibrates an already exported model in place (the sidecar only: the ONNX
file and its sha256 do not change).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt
import polars as pl

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.geodesy import FloatArray, haversine_km
from service.core.kinematics import constant_velocity, dead_reckoning, stay_put
from service.core.uncertainty import (
    BACKTEST_EDGES_KM,
    COVERAGE,
    DEFAULT_EVIDENCE,
    EVIDENCE,
    FORMAT_VERSION,
    MIN_EVIDENCE_H,
    SCALE_FLOOR_KM,
    SPEED_EDGES_KM_H,
    Evidence,
    MethodCalibration,
    NormalisedCalibration,
    RadiusCalibration,
    Situation,
    bin_index,
    conformal_quantile,
    situation_of,
)
from service.forecasting import Method, ServingPolicy, forecast_tracks
from service.window_store import Track

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Index of the origin in a window's hourly points.
ORIGIN = HISTORY_STEPS
#: Most calibration windows :func:`calibrate` forecasts (a random subset beyond that).
MAX_CALIBRATION_WINDOWS = 20_000
#: Forecasts ``(lat, lon)`` ``[S, H]`` (deg) from the origin of each window.
Forecaster = Callable[["Windows"], tuple[FloatArray, FloatArray]]

#: How the normalised fit pools the scores of calibration windows from several source files
#: (``groups``; :func:`pooled_quantile`): ``windows``, every window counts once (the quantile
#: of the pooled scores: a large file sets the radius of every other); ``files``, every file
#: counts the same (the quantile of the equal mixture of the files' scores); ``worst``, the
#: largest of the files' own quantiles (each file covered on its own).
Pooling = Literal["windows", "files", "worst"]
POOLINGS: Final[tuple[Pooling, ...]] = ("windows", "files", "worst")
#: What ``vts export`` and :func:`calibrate` use.
DEFAULT_POOLING: Final[Pooling] = "windows"


def pooled_quantile(
    scores: FloatArray,
    groups: npt.NDArray[Any] | None,
    *,
    coverage: float,
    pooling: Pooling,
    min_n: int,
) -> float | None:
    """The conformal quantile of ``scores`` ``[n]`` pooled over their ``groups`` ``[n]`` (source
    files) as ``pooling`` says (:data:`Pooling`). Only files with ``min_n`` finite scores count
    as files of their own; with fewer than two such files (or no ``groups``, or ``windows``) it
    is the pooled :func:`~service.core.uncertainty.conformal_quantile`.

    ``files``: the smallest score ``t`` with ``mean_g #{s_g <= t} / (n_g + 1) >= coverage``, each
    file's finite-sample rank (the ``n_g + 1``) weighted equally; None if no score reaches it.
    """
    s = np.asarray(scores, np.float64)
    ok = np.isfinite(s)
    if groups is None or pooling == "windows":
        return conformal_quantile(s[ok], coverage)
    g = np.asarray(groups)[ok]
    s = s[ok]
    names, counts = np.unique(g, return_counts=True)
    files = [name for name, c in zip(names, counts, strict=True) if c >= min_n]
    if len(files) < 2:
        return conformal_quantile(s, coverage)
    if pooling == "worst":
        own = [conformal_quantile(s[g == name], coverage) for name in files]
        return None if any(q is None for q in own) else float(max(q for q in own if q is not None))
    keep = np.isin(g, files)
    s, g = s[keep], g[keep]
    n_of = {name: int((g == name).sum()) for name in files}
    weight = np.array([1.0 / (len(files) * (n_of[name] + 1)) for name in g])
    order = np.argsort(s, kind="stable")
    reached = np.flatnonzero(np.cumsum(weight[order]) >= coverage - 1e-12)
    return float(s[order][reached[0]]) if reached.size else None


def _radii(errors_km: FloatArray, coverage: float, min_n: int) -> list[float] | None:
    """Per-horizon conformal radii of ``[n, H]`` errors, made non-decreasing in the horizon;
    None when any horizon has fewer than ``min_n`` finite errors."""
    out: list[float] = []
    for k in range(errors_km.shape[1]):
        e = errors_km[:, k]
        q = conformal_quantile(e, coverage) if np.isfinite(e).sum() >= min_n else None
        if q is None:
            return None
        out.append(q)
    return [float(x) for x in np.maximum.accumulate(out)]


def method_table(
    errors_km: FloatArray,
    speed_bin: npt.NDArray[np.int64],
    backtest_bin: npt.NDArray[np.int64],
    *,
    n_speed: int,
    n_backtest: int,
    coverage: float,
    min_cell_n: int,
) -> MethodCalibration | None:
    """One method's radii from its errors ``[S, H]`` and each window's bins (None: too few)."""
    overall = _radii(errors_km, coverage, min_cell_n)
    if overall is None:
        return None
    by_speed: list[list[float] | None] = []
    by_cell: list[list[list[float] | None]] = []
    n_by_cell: list[list[int]] = []
    for s in range(n_speed):
        in_s = speed_bin == s
        by_speed.append(_radii(errors_km[in_s], coverage, min_cell_n))
        row: list[list[float] | None] = []
        counts: list[int] = []
        for b in range(n_backtest):
            cell = in_s & (backtest_bin == b)
            row.append(_radii(errors_km[cell], coverage, min_cell_n))
            counts.append(int(np.isfinite(errors_km[cell, 0]).sum()))
        by_cell.append(row)
        n_by_cell.append(counts)
    return MethodCalibration(
        n=int(np.isfinite(errors_km[:, 0]).sum()),
        radius90_km=overall,
        by_speed=by_speed,
        by_cell=by_cell,
        n_by_cell=n_by_cell,
    )


def normalised_fit(
    errors_km: FloatArray,
    situation: Situation,
    *,
    coverage: float,
    min_n: int,
    evidence: tuple[Evidence, ...] = EVIDENCE,
    floor_km: float = SCALE_FLOOR_KM,
    groups: npt.NDArray[Any] | None = None,
    pooling: Pooling = DEFAULT_POOLING,
) -> NormalisedCalibration | None:
    """One method's normalised radius from its errors ``[S, H]`` and the windows' situations.

    For every candidate evidence: scores ``error / (floor + evidence_k)`` and their conformal
    quantile ``q_k`` per horizon (the finite-sample rank, :func:`conformal_quantile`; with
    ``groups``, pooled over the source files as ``pooling`` says, :func:`pooled_quantile`). Which
    candidate: with ``groups`` (each window's source file) of two or more groups, the one that
    carries its coverage best between them (the smallest worst ``|coverage - nominal|`` over the
    groups and horizons when ``q_k`` is fitted on the other groups, :func:`cross_group_gap`; ties
    to the sharper); else the sharpest (smallest mean radius ``q_k * scale`` over the windows
    and horizons). None when no candidate has ``min_n`` scores at every horizon. Nothing else is
    fitted: the quantiles always come from all the windows.
    """
    h = errors_km.shape[1]
    fits: dict[Evidence, tuple[list[float], list[float], int, FloatArray]] = {}
    for cand in evidence:
        ev = situation.evidence_for(cand)
        if ev is None or ev.shape[1] < h:
            continue
        scale = floor_km + ev[:, :h]
        quantiles: list[float] = []
        means: list[float] = []
        n = 0
        for k in range(h):
            ok = np.isfinite(errors_km[:, k]) & np.isfinite(scale[:, k])
            q = pooled_quantile(
                errors_km[ok, k] / scale[ok, k],
                None if groups is None else np.asarray(groups)[ok],
                coverage=coverage,
                pooling=pooling,
                min_n=min_n,
            )
            if q is None or int(ok.sum()) < min_n:
                break
            quantiles.append(q)
            means.append(float(np.mean(q * scale[ok, k])))
            n = int(ok.sum()) if k == 0 else n
        if len(quantiles) == h:
            fits[cand] = (quantiles, means, n, scale)
    if not fits:
        return None
    sharp: dict[Evidence, float] = {name: float(np.mean(f[1])) for name, f in fits.items()}
    gaps: dict[Evidence, float] = {}
    if groups is not None and np.unique(groups).size >= 2:
        for name, f in fits.items():
            gap = cross_group_gap(errors_km, f[3], groups, coverage=coverage, min_n=min_n)
            if gap is not None:
                gaps[name] = gap
    if gaps:
        name = min(gaps, key=lambda c: (round(gaps[c], 3), sharp[c]))
    else:
        name = min(sharp, key=sharp.__getitem__)
    quantiles, means, n, _ = fits[name]
    return NormalisedCalibration(
        evidence=name,
        floor_km=floor_km,
        quantile=quantiles,
        n=n,
        min_history_h=MIN_EVIDENCE_H,
        mean_radius_km=means,
        candidates_mean_radius_km={str(k): v for k, v in sharp.items()},
        candidates_cross_group_gap={str(k): v for k, v in gaps.items()},
    )


def cross_group_gap(
    errors_km: FloatArray,
    scale: FloatArray,
    groups: npt.NDArray[Any],
    *,
    coverage: float,
    min_n: int,
) -> float | None:
    """The worst ``|coverage - nominal|`` over groups ``g`` and horizons of the radius whose
    quantile is fitted on the windows of the other groups and tested on those of ``g`` (None
    when no group and its complement both have ``min_n`` scores)."""
    worst: float | None = None
    for g in np.unique(groups):
        test = groups == g
        for k in range(errors_km.shape[1]):
            ok = np.isfinite(errors_km[:, k]) & np.isfinite(scale[:, k])
            fit, held = ok & ~test, ok & test
            if fit.sum() < min_n or held.sum() < min_n:
                continue
            q = conformal_quantile(errors_km[fit, k] / scale[fit, k], coverage)
            if q is None:
                continue
            got = float(np.mean(errors_km[held, k] <= q * scale[held, k]))
            worst = max(worst or 0.0, abs(got - coverage))
    return worst


def kinematic_forecasts(windows: Windows, steps: int) -> dict[str, tuple[FloatArray, FloatArray]]:
    """The fallbacks' forecasts from every window's origin (dead reckoning only where the
    windows report SOG and COG)."""
    lat = windows.lat[:, : ORIGIN + 1]
    lon = windows.lon[:, : ORIGIN + 1]
    out = {
        Method.CONSTANT_VELOCITY.value: constant_velocity(lat, lon, steps),
        Method.STAY_PUT.value: stay_put(lat[:, -1], lon[:, -1], steps),
    }
    dr_lat, dr_lon = dead_reckoning(lat[:, -1], lon[:, -1], windows.sog_kn, windows.cog_deg, steps)
    out[Method.DEAD_RECKONING.value] = (dr_lat, dr_lon)  # NaN rows where SOG/COG are missing
    return out


def window_errors_km(windows: Windows, lat: FloatArray, lon: FloatArray) -> FloatArray:
    """``[S, H]`` haversine errors against each window's truth (NaN where there is none)."""
    h = lat.shape[1]
    truth_lat = windows.lat[:, ORIGIN + 1 : ORIGIN + 1 + h]
    truth_lon = windows.lon[:, ORIGIN + 1 : ORIGIN + 1 + h]
    return haversine_km(lat, lon, truth_lat, truth_lon)


def calibrate(
    forecaster: Forecaster | None,
    windows: Windows,
    *,
    method: str = Method.CNN_PPO.value,
    kinematic: bool = True,
    coverage: float = COVERAGE,
    min_cell_n: int = 40,
    speed_edges_km_h: tuple[float, ...] = SPEED_EDGES_KM_H,
    backtest_edges_km: tuple[float, ...] = BACKTEST_EDGES_KM,
    steps: int = MAX_HORIZON_H,
    source: dict[str, Any] | None = None,
    normalised: bool = True,
    evidence: tuple[Evidence, ...] = DEFAULT_EVIDENCE,
    floor_km: float = SCALE_FLOOR_KM,
    groups: npt.NDArray[Any] | None = None,
    pooling: Pooling = DEFAULT_POOLING,
    max_windows: int | None = MAX_CALIBRATION_WINDOWS,
) -> RadiusCalibration:
    """The ``radius90_km`` table of ``forecaster`` (as ``method``) and the kinematic fallbacks.

    Args:
        forecaster: the model's forecasts from each window's origin (:func:`service_forecaster`);
            None calibrates the kinematic methods only.
        windows: calibration windows (11 hourly points of history + up to 4 of truth) the model
            was not fitted on: the validation voyages.
        method: the API method name the forecaster's radii are stored under.
        kinematic: also calibrate constant velocity, stay-put and (where the windows carry
            SOG/COG) dead reckoning, the service's fallbacks.
        coverage: the nominal coverage (0.9 for ``radius90_km``).
        min_cell_n: fewest errors a bin or cell needs for its own radius.
        source: provenance stored with the table.
        normalised: also fit the normalised radius of every method (format 2,
            :func:`normalised_fit`); False writes a format-1 table only.
        evidence: the candidate evidence of the normalised scale (default ``reach`` alone;
            :data:`service.core.uncertainty.EVIDENCE` lets the fit pick among all).
        floor_km: the floor of the normalised scale.
        groups: ``[S]`` each window's source file (:func:`window_sources`): the evidence is then
            the one whose coverage carries best between the files (when there are several
            candidates), and the quantiles are pooled over the files as ``pooling`` says;
            None: the sharpest, every window counted once.
        pooling: how the normalised quantiles pool the files of ``groups`` (:data:`Pooling`).
        max_windows: at most this many windows, drawn at random (seed 0) when there are more,
            so a large user dataset calibrates in bounded time (a random subset is as
            exchangeable with new forecasts as the whole); None: all.
    """
    from training.data.dataset import random_subset

    total = len(windows)
    keep = random_subset(total, max_windows)
    if keep is not None:
        windows = windows.subset(keep)
        groups = None if groups is None else np.asarray(groups)[keep]
    forecasts: dict[str, tuple[FloatArray, FloatArray]] = {}
    if forecaster is not None:
        forecasts[method] = forecaster(windows)
    if kinematic:
        forecasts.update(kinematic_forecasts(windows, steps))
    hist_h = np.full(len(windows), HISTORY_STEPS)
    situation = situation_of(
        windows.lat[:, : ORIGIN + 1], windows.lon[:, : ORIGIN + 1], hist_h, windows.sog_kn
    )
    s_bin = bin_index(situation.speed_km_h, list(speed_edges_km_h))
    b_bin = bin_index(situation.backtest_km, list(backtest_edges_km))
    tables: dict[str, MethodCalibration] = {}
    scaled: dict[str, NormalisedCalibration] = {}
    for name, (lat, lon) in forecasts.items():
        errors = window_errors_km(windows, lat, lon)
        if normalised:
            fit = normalised_fit(
                errors,
                situation,
                coverage=coverage,
                min_n=min_cell_n,
                evidence=evidence,
                floor_km=floor_km,
                groups=groups,
                pooling=pooling,
            )
            if fit is not None:
                scaled[name] = fit
        table = method_table(
            errors,
            s_bin,
            b_bin,
            n_speed=len(speed_edges_km_h) + 2,
            n_backtest=len(backtest_edges_km) + 2,
            coverage=coverage,
            min_cell_n=min_cell_n,
        )
        if table is not None:
            tables[name] = table
    return RadiusCalibration(
        format_version=FORMAT_VERSION if normalised else 1,
        coverage=coverage,
        speed_edges_km_h=list(speed_edges_km_h),
        backtest_edges_km=list(backtest_edges_km),
        min_cell_n=min_cell_n,
        horizons_h=steps,
        methods=tables,
        source={
            "windows": len(windows),
            "windows_available": total,
            "pooling": pooling if groups is not None else "windows",
            **(source or {}),
        },
        normalised=scaled,
    )


def window_tracks(
    windows: Windows, points: pl.DataFrame | None = None, *, step_s: int = 300
) -> list[Track]:
    """Each window's history as the service would hold it at the origin.

    With ``points`` (the dataset's per-minute points): the voyage's points of the 10 h before the
    origin every ``step_s`` seconds, ending at the origin (the window store's 300 s slots), with
    their SOG/COG, so a model that reads the fine track (time since the last fix, current
    velocity) sees what it sees online. Without: the window's 11 hourly points, SOG/COG at the
    origin only.
    """
    h = ORIGIN + 1
    if points is None:
        return [
            _track(
                int(windows.mmsi[i]),
                windows.t_s[i, :h],
                windows.lat[i, :h],
                windows.lon[i, :h],
                np.r_[np.full(h - 1, np.nan), windows.sog_kn[i]],
                np.r_[np.full(h - 1, np.nan), windows.cog_deg[i]],
            )
            for i in range(len(windows))
        ]
    cols = ["voyage_idx", "t_s", "lat", "lon", "sog_kn", "cog_deg"]
    frame = points.select([c for c in cols if c in points.columns]).sort(["voyage_idx", "t_s"])
    voyage = np.ascontiguousarray(frame.get_column("voyage_idx").to_numpy())
    t = frame.get_column("t_s").to_numpy().astype(np.float64)
    lat = frame.get_column("lat").to_numpy()
    lon = frame.get_column("lon").to_numpy()
    nan = np.full(t.size, np.nan)
    sog = frame.get_column("sog_kn").to_numpy() if "sog_kn" in frame.columns else nan
    cog = frame.get_column("cog_deg").to_numpy() if "cog_deg" in frame.columns else nan
    # Each window's voyage's rows, found once for all windows: one search per window over the
    # whole points array cost 8 ms a window on a season's 15 M points (bench_retrain_scale).
    wanted = np.asarray(windows.voyage_idx).astype(voyage.dtype)
    los = np.searchsorted(voyage, wanted, side="left")
    his = np.searchsorted(voyage, wanted, side="right")
    tracks = []
    for i in range(len(windows)):
        origin, first = float(windows.t_s[i, ORIGIN]), float(windows.t_s[i, 0])
        lo, hi = int(los[i]), int(his[i])
        a = lo + int(np.searchsorted(t[lo:hi], first, side="left"))
        b = lo + int(np.searchsorted(t[lo:hi], origin, side="right"))
        sel = np.arange(a, b)
        sel = sel[np.mod(origin - t[sel], step_s) == 0]
        assert sel.size and t[sel[-1]] == origin, f"window {i}: origin not among the points"
        tracks.append(_track(int(windows.mmsi[i]), t[sel], lat[sel], lon[sel], sog[sel], cog[sel]))
    return tracks


def _track(
    mmsi: int,
    t_s: npt.ArrayLike,
    lat: npt.ArrayLike,
    lon: npt.ArrayLike,
    sog: npt.ArrayLike,
    cog: npt.ArrayLike,
) -> Track:
    t = np.asarray(t_s, np.float64)
    return Track(
        mmsi=mmsi,
        t_s=t,
        lat_deg=np.asarray(lat, np.float64),
        lon_deg=np.asarray(lon, np.float64),
        sog_kn=np.asarray(sog, np.float64),
        cog_deg=np.asarray(cog, np.float64),
        heading_deg=np.full(t.size, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def service_forecaster(
    policy: ServingPolicy, steps: int = MAX_HORIZON_H, *, points: pl.DataFrame | None = None
) -> Forecaster:
    """The service's own forecasting (:func:`service.forecasting.forecast_tracks`) as a
    forecaster on :func:`window_tracks` (from the dataset's ``points`` when given): every
    window must get the model (10 h of history), never a fallback."""

    def forecast(windows: Windows) -> tuple[FloatArray, FloatArray]:
        tracks = window_tracks(windows, points)
        answers = forecast_tracks(tracks=tracks, policy=policy, horizon_h=steps)
        methods = {a.method for a in answers}
        assert methods <= {Method.CNN_PPO}, f"calibration windows got fallbacks: {methods}"
        lat = np.array([[p.lat_deg for p in a.points] for a in answers], np.float64)
        lon = np.array([[p.lon_deg for p in a.points] for a in answers], np.float64)
        return lat.reshape(len(windows), steps), lon.reshape(len(windows), steps)

    return forecast


def validation_windows(
    data: Path,
    preset_name: str,
    *,
    holdout_source: str | None = None,
    seed: int | None = None,
    split: str = "voyage",
) -> Windows:
    """The validation windows ``vts train`` held out for ``preset_name`` (every window of the
    validation voyages, as the gated run draws them: ``training.commands.train._gated_windows``;
    with ``holdout_source`` those of the other source files' voyages; with ``split="time"``
    the validation voyages carved out of the windows before the time cut). The validation
    voyages are drawn with the run's ``seed`` (:func:`run_validation_seed`; None: the
    preset's), so a run trained with ``--seed 0`` is calibrated on its own held-out voyages."""
    import dataclasses

    from training.commands.train import _gated_windows, make_preset
    from training.data.dataset import load_dataset

    preset = make_preset(preset_name)
    if seed is not None:
        preset = dataclasses.replace(preset, seed=int(seed))
    _, val, _, _ = _gated_windows(load_dataset(data), preset, holdout_source, split)
    return val


def run_validation_windows(data: Path, training: Mapping[str, Any]) -> Windows:
    """:func:`validation_windows` of a run from its ``train_log.json`` (or a sidecar's
    ``training`` block): its preset, held-out file, split kind and validation seed."""
    split = training.get("split") or {}
    kind = str(split.get("kind") or "voyage") if isinstance(split, Mapping) else "voyage"
    holdout = training.get("holdout_source")
    if holdout is None and isinstance(split, Mapping):
        holdout = split.get("holdout_source")
    return validation_windows(
        data,
        str(training.get("preset") or "full"),
        holdout_source=holdout,
        seed=run_validation_seed(training),
        split=kind,
    )


def run_validation_seed(training: Mapping[str, Any]) -> int | None:
    """The seed a run's validation voyages were drawn with, from its ``train_log.json`` (or the
    sidecar's ``training`` block): a seed ensemble's ``validation_seed``, else the run's
    ``seed``; None when neither is recorded (the preset's seed)."""
    ensemble = training.get("ensemble")
    if isinstance(ensemble, Mapping) and ensemble.get("validation_seed") is not None:
        return int(ensemble["validation_seed"])
    seed = training.get("seed")
    return None if seed is None else int(seed)


def window_sources(data: Path, windows: Windows) -> npt.NDArray[np.str_]:
    """``[S]`` the source file of each window's voyage (the ``groups`` of :func:`calibrate`)."""
    from training.data.dataset import load_dataset

    voyages = load_dataset(data).voyages
    by_idx = dict(
        zip(
            voyages.get_column("voyage_idx").to_list(),
            voyages.get_column("source").to_list(),
            strict=True,
        )
    )
    return np.array([by_idx[int(v)] for v in windows.voyage_idx], dtype=np.str_)


def dataset_points(data: Path) -> pl.DataFrame:
    """The per-minute points of a prepared dataset (for :func:`window_tracks`)."""
    from training.data.dataset import load_dataset

    return load_dataset(data).points


def calibrate_model_file(model_path: Path, data: Path, *, preset: str | None = None) -> Any:
    """Recalibrate an exported model's sidecar in place on its run's validation windows; returns
    the updated :class:`service.core.model_card.ModelCard`."""
    from service.core.model_card import ModelCard, sidecar_path
    from service.predictor import OnnxPolicy
    from training.provenance import code_revision

    card_path = sidecar_path(model_path)
    card = ModelCard.load(card_path)
    name = preset or str(card.training.get("preset") or "full")
    windows = run_validation_windows(data, {**card.training, "preset": name})
    policy = OnnxPolicy(model_path)
    card.calibration = calibrate(
        service_forecaster(policy, points=dataset_points(data)),
        windows,
        source={
            "split": "validation voyages of vts train",
            "preset": name,
            "data": str(data),
            "command": f"python -m training.evaluation.calibration --data {data} "
            f"--model {model_path}",
            "code_revision": code_revision(),
        },
    )
    card.save(card_path)
    return card


def main(argv: list[str] | None = None) -> int:
    """Recalibrate a model sidecar (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--model", type=Path, default=Path("models/cnn_ppo_actor.onnx"))
    parser.add_argument("--preset", default=None, help="default: the sidecar's training preset")
    args = parser.parse_args(argv)
    card = calibrate_model_file(args.model, args.data, preset=args.preset)
    table = card.calibration
    assert table is not None
    for name, m in table.methods.items():
        radii = " / ".join(f"{r:.2f}" for r in m.radius90_km)
        print(f"{name}: n = {m.n}, overall radius90 {radii} km")
    for name, fit in table.normalised.items():
        q = " / ".join(f"{x:.2f}" for x in fit.quantile)
        print(f"{name}: normalised on {fit.evidence}, q {q}")
    print(f"wrote the calibration into {args.model.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
