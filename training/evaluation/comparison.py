"""Scoring CNN-PPO and every baseline on identical samples: metrics, comparisons, orchestration.

The numbers of ``reports/evaluation.{md,json}`` come from here:

- errors per horizon: latitude and longitude error (deg, longitude modulo 360), haversine
  distance (km, R = 6371.004 km); RMSE of each, mean and median distance;
- identical samples: every method is scored on the same test windows, those with all four future
  hours (the 1-4 h table), and on every test window with its next hour (the 1 h table);
- differences between two methods with a 95 % interval from a bootstrap over voyages (windows of
  one voyage overlap, so they are resampled together);
- the shipped model is scored through :func:`service.core.rollout.rollout` with
  :class:`service.predictor.OnnxPolicy`, the code path of the API.

Fitted baselines are cached under ``var/`` keyed by the training data, the method's settings and
the source of the modules that decide it, so a re-run after a new model is exported refits
nothing; forecasts and latencies are always computed afresh.
"""

from __future__ import annotations

import hashlib
import importlib.util
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import polars as pl
import torch

from service.core.ais import MAX_HORIZON_H
from service.core.features import FeatureConfig
from service.core.geodesy import FloatArray, delta_lon_deg, haversine_km
from service.core.priors import lead_times_s
from service.core.resample import interp_track
from service.core.rollout import Policy, rollout, rollout_fine
from training.baselines.base import ORIGIN, Forecaster, future, history

if TYPE_CHECKING:
    from training.data.dataset import Windows

#: Figures the DESIGN quotes from the paper (NOAA 2024 cargo), distance RMSE in km by horizon.
PAPER_KM: dict[str, dict[int, float]] = {
    "CNN-PPO": {1: 4.29, 4: 11.29},
    "CNN (supervised)": {1: 4.65},
    "GCN": {1: 4.45},
}
#: Published dead reckoning on open-sea cargo traffic at 1 h (DESIGN, "Baselines the paper left
#: out"), a different data set from the paper's.
PUBLISHED_DEAD_RECKONING_KM_1H = 1.55


# -- metrics ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HorizonErrors:
    """Signed and distance errors ``[S, H]`` of forecasts against the truth."""

    dlat_deg: FloatArray
    """Predicted minus true latitude (deg)."""
    dlon_deg: FloatArray
    """Predicted minus true longitude (deg), the short way round."""
    dist_km: FloatArray
    """Haversine distance between forecast and truth (km)."""


def horizon_errors(
    pred_lat: FloatArray, pred_lon: FloatArray, true_lat: FloatArray, true_lon: FloatArray
) -> HorizonErrors:
    """Errors of ``[S, H]`` forecasts against ``[S, H]`` true positions (deg)."""
    assert pred_lat.shape == true_lat.shape, (
        f"forecasts {pred_lat.shape} and truth {true_lat.shape} must align sample by sample and "
        "horizon by horizon"
    )
    return HorizonErrors(
        dlat_deg=np.asarray(pred_lat - true_lat, np.float64),
        dlon_deg=delta_lon_deg(true_lon, pred_lon),
        dist_km=haversine_km(pred_lat, pred_lon, true_lat, true_lon),
    )


def rmse(values: npt.ArrayLike, axis: int = 0) -> FloatArray:
    """Root mean square along ``axis``."""
    v = np.asarray(values, np.float64)
    return np.asarray(np.sqrt(np.mean(v * v, axis=axis)), np.float64)


def summarise(errors: HorizonErrors) -> list[dict[str, float]]:
    """Per horizon (list index = horizon - 1): RMSE of latitude (deg), longitude (deg) and
    distance (km), mean and median distance (km), and the sample count.

    Every error must be finite: methods are compared on identical samples only.
    """
    assert np.all(np.isfinite(errors.dist_km)), "non-finite errors: samples are not identical"
    lat, lon, dist = rmse(errors.dlat_deg), rmse(errors.dlon_deg), rmse(errors.dist_km)
    return [
        {
            "horizon_h": k + 1,
            "rmse_lat_deg": float(lat[k]),
            "rmse_lon_deg": float(lon[k]),
            "rmse_km": float(dist[k]),
            "mean_km": float(np.mean(errors.dist_km[:, k])),
            "median_km": float(np.median(errors.dist_km[:, k])),
            "n": int(errors.dist_km.shape[0]),
        }
        for k in range(errors.dist_km.shape[1])
    ]


def complete_windows(windows: Windows, steps: int) -> npt.NDArray[np.int64]:
    """Indices of windows whose history and first ``steps`` future hours are all known."""
    lat = windows.lat[:, : ORIGIN + 1 + steps]
    lon = windows.lon[:, : ORIGIN + 1 + steps]
    ok = (np.asarray(windows.n_future) >= steps) & np.isfinite(lat).all(1) & np.isfinite(lon).all(1)
    return np.flatnonzero(ok)


def bootstrap_rmse_difference(
    dist_a_km: FloatArray,
    dist_b_km: FloatArray,
    groups: npt.ArrayLike,
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """RMSE(a) - RMSE(b) per horizon with a 95 % percentile interval from a cluster bootstrap.

    ``dist_*_km`` are ``[S, H]`` distance errors of two methods on the same samples; ``groups``
    ``[S]`` labels the cluster (voyage) of each sample, and clusters are resampled with
    replacement. Returns ``(difference, low, high)``, each ``[H]``; negative means a is better.
    """
    a = np.asarray(dist_a_km, np.float64) ** 2
    b = np.asarray(dist_b_km, np.float64) ** 2
    _, cluster = np.unique(np.asarray(groups), return_inverse=True)
    n_clusters = int(cluster.max()) + 1
    # Per-cluster sums of squared errors and counts: a resample is a weighted sum of them.
    sum_a = np.zeros((n_clusters, a.shape[1]))
    sum_b = np.zeros((n_clusters, b.shape[1]))
    np.add.at(sum_a, cluster, a)
    np.add.at(sum_b, cluster, b)
    count = np.bincount(cluster, minlength=n_clusters).astype(np.float64)
    rng = np.random.default_rng(seed)
    weights = rng.multinomial(n_clusters, np.full(n_clusters, 1.0 / n_clusters), size=n_boot)
    weights = weights.astype(np.float64)
    n = weights @ count
    diff_boot = np.sqrt((weights @ sum_a) / n[:, None]) - np.sqrt((weights @ sum_b) / n[:, None])
    diff = rmse(dist_a_km) - rmse(dist_b_km)
    low, high = np.percentile(diff_boot, [2.5, 97.5], axis=0)
    return np.asarray(diff), np.asarray(low), np.asarray(high)


def verdict_words(diff_km: float, low_km: float, high_km: float, other: str) -> str:
    """Plain words for "CNN-PPO minus ``other``" RMSE with its 95 % interval (km)."""
    if high_km < 0:
        return f"beats {other} by {-diff_km:.2f} km (95 % CI {-high_km:.2f} to {-low_km:.2f})"
    if low_km > 0:
        return (
            f"does NOT beat {other}: worse by {diff_km:.2f} km (95 % CI {low_km:.2f} to "
            f"{high_km:.2f})"
        )
    side = "better" if diff_km < 0 else "worse"
    return (
        f"does NOT clearly beat {other}: {abs(diff_km):.2f} km {side}, within noise "
        f"(95 % CI {low_km:+.2f} to {high_km:+.2f})"
    )


# -- the shipped model as a forecaster -----------------------------------------------------------
class PolicyForecaster:
    """A deterministic policy (e.g. :class:`service.predictor.OnnxPolicy`) rolled out with
    :func:`service.core.rollout.rollout` exactly as the service does."""

    family = "neural"

    def __init__(
        self, name: str, policy: Policy, config: FeatureConfig, *, chunk: int = 4096
    ) -> None:
        self.name = name
        self.policy = policy
        self.feature_config = config
        self.chunk = chunk

    def fit(self, train: Windows) -> None:
        """The policy is already trained."""

    @property
    def uses_fine(self) -> bool:
        """A gated actor (a sidecar with ``state_input``) reads each vessel's 5-minute fine track
        as well as the hourly history: it forecasts through :meth:`predict_fine`."""
        return getattr(self.policy, "state_input", None) is not None

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """``steps`` autoregressive hourly positions, ``chunk`` windows per policy call."""
        out_lat = np.empty((len(hist_lat_deg), steps))
        out_lon = np.empty((len(hist_lat_deg), steps))
        for lo in range(0, len(hist_lat_deg), self.chunk):
            sl = slice(lo, lo + self.chunk)
            out_lat[sl], out_lon[sl] = rollout(
                hist_lat_deg[sl], hist_lon_deg[sl], self.policy, self.feature_config, steps
            )
        return out_lat, out_lon

    def predict_fine(self, samples: SampleSet, steps: int) -> tuple[FloatArray, FloatArray]:
        """A gated actor's forecasts on ``samples`` (which carry fine tracks): the state vector
        from each fine track and the service's loop (:func:`service.core.rollout.rollout_fine`, what
        the service runs on its stored windows)."""
        assert samples.fine_lat is not None and samples.fine_lon is not None, (
            f"sample set {samples.name!r} has no fine tracks for a gated model"
        )
        act = self.policy.act  # type: ignore[attr-defined]
        out_lat = np.empty((len(samples), steps))
        out_lon = np.empty((len(samples), steps))
        for lo in range(0, len(samples), self.chunk):
            sl = slice(lo, lo + self.chunk)
            out_lat[sl], out_lon[sl] = rollout_fine(
                samples.hist_lat[sl],
                samples.hist_lon[sl],
                samples.fine_lat[sl],
                samples.fine_lon[sl],
                samples.sog_kn[sl],
                samples.cog_deg[sl],
                act,
                self.feature_config,
                steps,
            )
        return out_lat, out_lon


# -- sample sets and method runs ----------------------------------------------------------------
@dataclass(frozen=True)
class SampleSet:
    """Histories to forecast from and the truth to score against (identical for every method)."""

    name: str
    hist_lat: FloatArray
    """``[S, 11]`` hourly history latitudes (deg), oldest first."""
    hist_lon: FloatArray
    sog_kn: FloatArray
    """``[S]`` last reported SOG (kn), NaN if unknown."""
    cog_deg: FloatArray
    true_lat: FloatArray
    """``[S, H]`` true positions 1..H hours after the origin (deg)."""
    true_lon: FloatArray
    groups: npt.NDArray[np.int64]
    """``[S]`` voyage of each sample (the bootstrap's clusters)."""
    lead_lat: FloatArray | None = None
    """``[S, 4]`` the track at :func:`service.core.priors.lead_times_s` of each origin (deg), for
    the methods that need the current velocity (``uses_leads``); None where unknown."""
    lead_lon: FloatArray | None = None
    fine_lat: FloatArray | None = None
    """``[S, FINE_POINTS]`` each origin's 5-minute fine track (:mod:`service.core.state`), for a
    gated model; None where unknown."""
    fine_lon: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.hist_lat)

    @property
    def steps(self) -> int:
        """Forecast horizon (hours)."""
        return int(self.true_lat.shape[1])

    @property
    def has_course(self) -> bool:
        """Whether every sample has a reported SOG and COG (dead reckoning applies)."""
        return bool(np.all(np.isfinite(self.sog_kn)) and np.all(np.isfinite(self.cog_deg)))

    def fingerprint(self) -> str:
        """Hash of the inputs and truth."""
        h = hashlib.sha256(self.name.encode())
        for arr in (self.hist_lat, self.hist_lon, self.sog_kn, self.cog_deg, self.true_lat):
            h.update(np.ascontiguousarray(arr, np.float64).tobytes())
        for lead in (self.lead_lat, self.lead_lon, self.fine_lat, self.fine_lon):
            if lead is not None:
                h.update(np.ascontiguousarray(lead, np.float64).tobytes())
        return h.hexdigest()

    def subset(self, index: npt.NDArray[np.bool_] | npt.NDArray[np.int64]) -> SampleSet:
        """The samples selected by a mask or an index array (same name)."""
        return SampleSet(
            name=self.name,
            hist_lat=self.hist_lat[index],
            hist_lon=self.hist_lon[index],
            sog_kn=self.sog_kn[index],
            cog_deg=self.cog_deg[index],
            true_lat=self.true_lat[index],
            true_lon=self.true_lon[index],
            groups=self.groups[index],
            lead_lat=None if self.lead_lat is None else self.lead_lat[index],
            lead_lon=None if self.lead_lon is None else self.lead_lon[index],
            fine_lat=None if self.fine_lat is None else self.fine_lat[index],
            fine_lon=None if self.fine_lon is None else self.fine_lon[index],
        )

    @classmethod
    def from_windows(
        cls, name: str, windows: Windows, steps: int, points: pl.DataFrame | None = None
    ) -> SampleSet:
        """The windows with every one of ``steps`` future hours known; with the dataset's
        per-minute ``points`` also their lead positions (:func:`window_leads`)."""
        w = windows.subset(complete_windows(windows, steps))
        lat, lon = history(w)
        tl, tn = future(w, steps)
        leads = window_leads(points, w) if points is not None else (None, None)
        from training.data.dataset import window_fine_tracks

        fine = window_fine_tracks(points, w) if points is not None else (None, None)
        return cls(
            name=name,
            hist_lat=lat,
            hist_lon=lon,
            sog_kn=np.asarray(w.sog_kn, np.float64),
            cog_deg=np.asarray(w.cog_deg, np.float64),
            true_lat=tl,
            true_lon=tn,
            groups=np.asarray(w.voyage_idx, np.int64),
            lead_lat=leads[0],
            lead_lon=leads[1],
            fine_lat=fine[0],
            fine_lon=fine[1],
        )


def window_leads(points: pl.DataFrame, windows: Windows) -> tuple[FloatArray, FloatArray]:
    """``[S, 4]`` lead positions (:func:`service.core.priors.lead_times_s` of each window's
    origin) interpolated on the window's voyage in the per-minute ``points`` (voyage_idx, t_s,
    lat, lon); clamped to the voyage's ends."""
    frame = points.select(["voyage_idx", "t_s", "lat", "lon"]).sort(["voyage_idx", "t_s"])
    voy = frame.get_column("voyage_idx").cast(pl.Int64).to_numpy()
    t = frame.get_column("t_s").cast(pl.Float64).to_numpy()
    lat = frame.get_column("lat").to_numpy()
    lon = frame.get_column("lon").to_numpy()
    tq = lead_times_s(windows.t_s[:, ORIGIN])
    vq = np.repeat(np.asarray(windows.voyage_idx, np.int64)[:, None], tq.shape[1], axis=1)
    flat_t, flat_v = tq.ravel(), vq.ravel()
    out_lat = np.full(flat_t.size, np.nan)
    out_lon = np.full(flat_t.size, np.nan)
    starts = np.searchsorted(voy, flat_v, side="left")
    stops = np.searchsorted(voy, flat_v, side="right")
    for v in np.unique(flat_v):
        rows = np.flatnonzero(flat_v == v)
        lo, hi = int(starts[rows[0]]), int(stops[rows[0]])
        if hi <= lo:
            continue
        out_lat[rows], out_lon[rows] = interp_track(t[lo:hi], lat[lo:hi], lon[lo:hi], flat_t[rows])
    return out_lat.reshape(tq.shape), out_lon.reshape(tq.shape)


@dataclass
class MethodRun:
    """One fitted method's forecasts on every sample set, and what it cost."""

    name: str
    family: str
    forecasts: dict[str, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    """Sample-set name -> ``(lat, lon)`` ``[S, H]``; absent where the method does not apply."""
    fit_seconds: float = float("nan")
    """Wall time of the fit (s); NaN for methods without one."""
    latency_ms: float = float("nan")
    """Median wall time of one single-vessel 4 h forecast (ms)."""
    info: dict[str, Any] = field(default_factory=dict)
    """Method-specific details for the report (tuned parameters, training curve)."""
    cached: bool = False
    """Whether the forecasts came from the cache."""

    def errors(self, samples: SampleSet) -> HorizonErrors | None:
        """Errors on ``samples``, or None where the method has no forecast there."""
        if samples.name not in self.forecasts:
            return None
        lat, lon = self.forecasts[samples.name]
        return horizon_errors(lat, lon, samples.true_lat, samples.true_lon)


def single_forecast_latency_ms(
    method: Forecaster, samples: SampleSet, *, repeats: int = 50, steps: int = MAX_HORIZON_H
) -> float:
    """Median wall time (ms) of one vessel's ``steps``-hour forecast, after two warm-up calls;
    the vessels cycle through the first ``repeats`` samples."""
    n = min(len(samples), repeats)
    assert n > 0, "latency needs at least one sample"
    times = []
    for i in range(repeats + 2):
        j = i % n
        one = samples.subset(np.arange(j, j + 1))
        start = time.perf_counter()
        forecast(method, one, steps)
        if i >= 2:
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000.0)


def forecast(method: Forecaster, samples: SampleSet, steps: int) -> tuple[FloatArray, FloatArray]:
    """``method``'s ``(lat, lon)`` ``[S, steps]`` on ``samples``: through ``predict_samples`` for
    a method that needs lead positions (``uses_leads``), NaN where the set has none."""
    if getattr(method, "uses_fine", False):
        if samples.fine_lat is None:
            nan = np.full((len(samples), steps), np.nan)
            return nan, nan.copy()
        return method.predict_fine(samples, steps)  # type: ignore[attr-defined,no-any-return]
    if getattr(method, "uses_leads", False):
        if samples.lead_lat is None:
            nan = np.full((len(samples), steps), np.nan)
            return nan, nan.copy()
        return method.predict_samples(samples, steps)  # type: ignore[attr-defined,no-any-return]
    return method.predict(
        samples.hist_lat, samples.hist_lon, samples.sog_kn, samples.cog_deg, steps
    )


def method_info(method: Forecaster) -> dict[str, Any]:
    """What a fitted method reports about itself: tuned parameters, fit log."""
    info: dict[str, Any] = {}
    for attr in ("q", "degree", "points", "sub", "shift_km"):
        if hasattr(method, attr):
            info[attr] = getattr(method, attr)
    log = getattr(method, "log", None)
    if log is not None and hasattr(log, "to_dict"):
        info["fit_log"] = log.to_dict()
    extra = getattr(method, "info", None)
    if isinstance(extra, dict):
        info.update(extra)
    return info


def fit_seconds_of(method: Forecaster, measured_s: float) -> float:
    """The method's own record of its training time, else the measured wall time of ``fit``."""
    log = getattr(method, "log", None)
    if log is not None and getattr(log, "seconds", 0.0):
        return float(log.seconds)
    own = getattr(method, "fit_seconds", None)
    if own is not None and np.isfinite(own):
        return float(own)
    return measured_s


@dataclass(frozen=True)
class MethodSpec:
    """How to build one method afresh (the cache needs to know without building it)."""

    name: str
    make: Callable[[], Forecaster]
    signature: str
    """Everything that changes the fitted method besides data and code (its settings)."""
    modules: tuple[str, ...] = ()
    """Modules whose source decides the fitted method (their hash is part of the cache key)."""
    fit: bool = True
    """Whether :meth:`Forecaster.fit` is called on the training windows."""
    cacheable: bool = True
    uses_leads: bool = False
    """Fitted with ``fit_samples`` on the training samples with lead positions."""


class FitCache:
    """Fitted methods on disk (pickled with :func:`torch.save`), keyed by :func:`fit_key`.

    Only fitted methods are cached, never forecasts: every run forecasts every sample set and
    measures every latency afresh, so a changed sample set never reuses stale numbers.
    """

    def __init__(self, root: Path | None) -> None:
        self.root = root
        if root is not None:
            root.mkdir(parents=True, exist_ok=True)

    def load(self, key: str) -> tuple[Forecaster, float] | None:
        """``(fitted method, fit seconds)`` under ``key``, or None."""
        if self.root is None or not (self.root / f"{key}.pt").is_file():
            return None
        blob = torch.load(self.root / f"{key}.pt", map_location="cpu", weights_only=False)
        return blob["method"], float(blob["fit_seconds"])

    def save(self, key: str, method: Forecaster, fit_seconds: float) -> None:
        """Store a fitted method under ``key``."""
        if self.root is None:
            return
        tmp = self.root / f"{key}.pt.tmp"
        torch.save({"method": method, "fit_seconds": fit_seconds}, tmp)
        tmp.replace(self.root / f"{key}.pt")


def module_fingerprint(modules: Sequence[str]) -> str:
    """Hash of the source files of ``modules`` (dotted names)."""
    h = hashlib.sha256()
    for name in sorted(modules):
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin is not None, f"module {name} not found"
        h.update(name.encode())
        h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()


def windows_fingerprint(windows: Windows) -> str:
    """Hash of the training windows a method is fitted on."""
    h = hashlib.sha256()
    for arr in (windows.lat, windows.lon, windows.sog_kn, windows.cog_deg, windows.voyage_idx):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def fit_key(spec: MethodSpec, train: Windows, train_samples: SampleSet | None = None) -> str:
    """Cache key of ``spec`` fitted on ``train`` (or ``train_samples`` for a method that uses
    lead positions): settings, code and data."""
    data = (
        train_samples.fingerprint()
        if spec.uses_leads and train_samples is not None
        else windows_fingerprint(train)
    )
    parts = [spec.name, spec.signature, module_fingerprint(spec.modules), data]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:32]


def run_method(
    spec: MethodSpec,
    train: Windows,
    sample_sets: Sequence[SampleSet],
    *,
    cache: FitCache,
    log: Callable[[str], None] = print,
    train_samples: SampleSet | None = None,
) -> MethodRun:
    """Fit ``spec``'s method on ``train`` (or take the fitted method from the cache), forecast
    every sample set and time one single-vessel forecast (one torch thread).

    A method that uses lead positions is fitted on ``train_samples`` instead. A set whose samples
    lack SOG/COG gets no dead-reckoning forecast (it is not scored there); one without lead
    positions none from a method that needs them.
    """
    if spec.uses_leads and spec.fit:
        assert train_samples is not None and train_samples.lead_lat is not None, (
            f"{spec.name} needs training samples with lead positions"
        )
    key = fit_key(spec, train, train_samples) if spec.fit and spec.cacheable else ""
    hit = cache.load(key) if key else None
    if hit is not None:
        method, fit_seconds = hit
        log(f"  {spec.name}: fitted method from the cache ({key})")
    else:
        method = spec.make()
        start = time.perf_counter()
        if spec.fit and spec.uses_leads:
            assert train_samples is not None
            log(f"  {spec.name}: fitting on {len(train_samples)} samples")
            method.fit_samples(train_samples)  # type: ignore[attr-defined]
        elif spec.fit:
            log(f"  {spec.name}: fitting on {len(train)} windows")
            method.fit(train)
        fit_seconds = (
            fit_seconds_of(method, time.perf_counter() - start) if spec.fit else float("nan")
        )
        if key:
            cache.save(key, method, fit_seconds)
    run = MethodRun(
        name=method.name,
        family=method.family,
        fit_seconds=fit_seconds,
        info=method_info(method),
        cached=hit is not None,
    )
    for samples in sample_sets:
        if len(samples) == 0:
            continue
        lat, lon = forecast(method, samples, samples.steps)
        if np.all(np.isfinite(lat)) and np.all(np.isfinite(lon)):
            run.forecasts[samples.name] = (lat, lon)
        elif np.any(np.isfinite(lat)):
            run.info.setdefault("partial_sets", []).append(samples.name)
    first = next((s for s in sample_sets if s.name in run.forecasts), None)
    if first is not None:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            run.latency_ms = single_forecast_latency_ms(method, first)
        finally:
            torch.set_num_threads(threads)
    log(
        f"  {spec.name}: fit {run.fit_seconds:.1f} s, one forecast {run.latency_ms:.2f} ms, "
        f"sets {sorted(run.forecasts)}"
    )
    return run


def comparisons(
    runs: Sequence[MethodRun], samples: SampleSet, model: str, others: Sequence[str]
) -> list[dict[str, Any]]:
    """``model`` against each of ``others`` on ``samples``: RMSE difference per horizon with its
    cluster-bootstrap 95 % interval and the verdict in words."""
    by_name = {r.name: r for r in runs}
    if model not in by_name:
        return []
    err_m = by_name[model].errors(samples)
    if err_m is None:
        return []
    out = []
    for other in others:
        if other not in by_name:
            continue
        err_o = by_name[other].errors(samples)
        if err_o is None:
            continue
        diff, low, high = bootstrap_rmse_difference(err_m.dist_km, err_o.dist_km, samples.groups)
        for k in range(samples.steps):
            out.append(
                {
                    "horizon_h": k + 1,
                    "other": other,
                    "rmse_diff_km": float(diff[k]),
                    "ci95_low_km": float(low[k]),
                    "ci95_high_km": float(high[k]),
                    "beats": bool(high[k] < 0),
                    "words": verdict_words(float(diff[k]), float(low[k]), float(high[k]), other),
                }
            )
    return out


def table(runs: Sequence[MethodRun], samples: SampleSet) -> dict[str, list[dict[str, float]]]:
    """Per method (that has forecasts on ``samples``): :func:`summarise` of its errors."""
    out = {}
    for run in runs:
        err = run.errors(samples)
        if err is not None:
            out[run.name] = summarise(err)
    return out
