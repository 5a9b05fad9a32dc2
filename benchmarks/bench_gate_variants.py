"""Cheap screens for issue 8's out-of-region gap, in the prior gate, and where the CNN-PPO loses.

    python benchmarks/bench_gate_variants.py --root var/rot --seeds 0,3,6 \\
        --out reports/gate-variants

Reads the rotations that ``python -m training.evaluation.cross_region --root ROOT`` built (each
rotation's ``dataset/``, ``judged.pkl`` and, where trained, ``forecasts/cnn-ppo-seed-S.npz``); no
test data is used for a choice. Two parts, printed and written to ``OUT.{md,json}``:

1. **Gate variants.** The prior gate (:class:`training.baselines.prior_gate.PriorGate`, fitted
   as ``cross_region`` fits it, on the rotation's training part with its own voyage-level early
   stopping) against variants that add one idea each, every one fitted at each seed:

   - a fourth prior, the mean velocity of the last 2 or 3 hours (``mean2``, ``mean3``), or the
     velocity of the constant-velocity Kalman filter over the hourly history with the process
     noise :class:`training.baselines.kalman.KalmanCV` tunes on the training windows
     (``kalman``), each with its own back-test (started 1, 2 and 3 h before the origin) as three
     more inputs: a smoothed velocity for craft whose last hour or last 15 minutes mislead;
   - the path length of the last 10 h and 3 h (km/h along the track) as two more inputs
     (``path``): activity, which straightness (chord / path) cannot tell from rest;
   - the live traffic around the vessel as one more input (``density``): how many other
     vessels (MMSIs) sent a raw report within :data:`DENSITY_RADIUS_KM` of the origin in the
     :data:`DENSITY_WINDOW_S` before it, counted in the raw tracktable file the window comes
     from (what a service could count in its window store): a harbour is crowded, open water
     is not;
   - a fourth prior, the centroid of the last 2 or 3 hourly positions held (``centroid2``,
     ``centroid3``: the shipped CNN-PPO's fourth prior), with its back-test as three inputs;
   - one more prior beside the three (``shuttle``, ``home``, ``lanes``) or beside them and the
     centroid (``centroid3+shuttle`` ...), with its back-test as three more inputs
     (:class:`FifthPriorGate`): where the vessel was a whole number of round trips ago
     (:func:`shuttle_prior`, plus its match distance), the point it sat longest at in its window
     (:func:`home_prior`, plus the share of the window spent there), or the traffic map's lane
     following (:class:`LanesGate`, out-of-fold maps for the training samples).

   Score: mean over seeds of the judged RMSE per horizon, and its change against the gate.
2. **Where the CNN-PPO loses to stay-put.** The judged forecasts split by the last hour's move
   and the last 15 minutes' fix speed, RMSE of stay-put, constant velocity, the gate (seed 0) and
   each CNN-PPO seed found.
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core.ais import MAX_HORIZON_H  # noqa: E402
from service.core.geodesy import FloatArray, from_local_km, haversine_km, to_local_km  # noqa: E402
from service.core.priors import LOOKBACKS_H, fix_velocity  # noqa: E402
from service.core.state import FINE_PER_HOUR  # noqa: E402
from training.baselines.base import local_history_km  # noqa: E402
from training.baselines.kalman import KalmanCV, kalman_cv_forecast_km  # noqa: E402
from training.baselines.prior_gate import PriorGate, PriorGateConfig  # noqa: E402
from training.data.dataset import Windows, load_dataset, make_windows  # noqa: E402
from training.data.readers import read_file, tracktable_paths  # noqa: E402
from training.evaluation.comparison import SampleSet, complete_windows  # noqa: E402
from training.evaluation.cross_region import TRAIN_OFFSETS_MIN, load_judged  # noqa: E402
from training.evaluation.scoring import ORIGIN, window_sources  # noqa: E402

VARIANTS = (
    "gate", "mean2", "mean3", "kalman", "path", "density", "centroid2", "centroid3",
    "shuttle", "centroid3+shuttle", "home", "centroid3+home", "lanes", "centroid3+lanes",
)  # fmt: skip
#: ``shuttle``: lags (5-minute fine steps) the period of a shuttling vessel is searched over.
SHUTTLE_MIN_LAG = 12
SHUTTLE_MAX_LAG = 48
#: ``density``: radius (km) and look-back (s) of the count of other vessels reporting nearby.
DENSITY_RADIUS_KM = 5.0
DENSITY_WINDOW_S = 600.0
#: Motion classes of part 2: (name, last-hour move km range, 15-minute fix speed km/h range).
CLASSES = (
    ("under 1 km in the last hour, fixes under 3 km/h", (0.0, 1.0), (0.0, 3.0)),
    ("under 1 km in the last hour, fixes 3 km/h or more", (0.0, 1.0), (3.0, np.inf)),
    ("1-5 km in the last hour", (1.0, 5.0), (0.0, np.inf)),
    ("5 km or more in the last hour", (5.0, np.inf), (0.0, np.inf)),
)


class ExtraPriorGate(PriorGate):
    """The gate with a fourth prior: a smoothed hourly velocity, and its back-test as inputs."""

    def __init__(self, config: PriorGateConfig, kind: str, kalman_q: float = 1.0) -> None:
        self.kind = kind
        self.kalman_q = kalman_q
        self.n_priors = PriorGate.n_priors + 1
        self.n_features = PriorGate.n_features + len(LOOKBACKS_H)
        super().__init__(config, name=f"prior gate + {kind}")

    def move_en_km(self, lat: FloatArray, lon: FloatArray) -> FloatArray:
        """``[S, 2]`` (east, north) km per hour of the smoothed velocity after histories
        ``[S, T]``."""
        if self.kind == "kalman":
            east, north = local_history_km(lat, lon)
            pe, pn = kalman_cv_forecast_km(east, north, 2, self.kalman_q)
            return np.stack([pe[:, 1] - pe[:, 0], pn[:, 1] - pn[:, 0]], axis=-1)
        hours = int(self.kind.removeprefix("mean"))
        east, north = to_local_km(lat[:, -1], lon[:, -1], lat[:, -1 - hours], lon[:, -1 - hours])
        return -np.stack([east, north], axis=-1) / hours

    def prior_positions(self, samples: SampleSet, steps: int) -> FloatArray:
        base = super().prior_positions(samples, steps)
        move = self.move_en_km(samples.hist_lat, samples.hist_lon)
        hours = np.arange(1, steps + 1, dtype=np.float64)[None, :, None]
        return np.concatenate([base, (move[:, None, :] * hours)[:, None]], axis=1)

    def features(self, samples: SampleSet) -> FloatArray:
        lat, lon = samples.hist_lat, samples.hist_lon
        cols = []
        for back in LOOKBACKS_H:
            past_lat, past_lon = lat[:, : lat.shape[1] - back], lon[:, : lon.shape[1] - back]
            move = self.move_en_km(past_lat, past_lon) * back
            end_lat, end_lon = from_local_km(
                past_lat[:, -1], past_lon[:, -1], move[:, 0], move[:, 1]
            )
            cols.append(np.log1p(haversine_km(end_lat, end_lon, lat[:, -1], lon[:, -1])))
        extra = np.nan_to_num(np.stack(cols, axis=1), nan=0.0, posinf=0.0, neginf=0.0)
        return np.concatenate([super().features(samples), extra], axis=1)


class CentroidGate(PriorGate):
    """The gate with a fourth prior, the centroid of the last ``hours`` hourly positions held
    at every horizon, and its back-test (started 1, 2 and 3 h before the origin) as three more
    inputs: where a ferry that shuttles or a tug that works one reach is, on average, when its
    next hours cannot be told from its last."""

    def __init__(self, config: PriorGateConfig, hours: int) -> None:
        self.hours = hours
        self.n_priors = PriorGate.n_priors + 1
        self.n_features = PriorGate.n_features + len(LOOKBACKS_H)
        super().__init__(config, name=f"prior gate + centroid {hours} h")

    def centroid_en_km(self, lat: FloatArray, lon: FloatArray) -> FloatArray:
        """``[S, 2]`` (east, north) km of the centroid of the last ``hours + 1`` positions of
        histories ``[S, T]``, from the newest."""
        east, north = to_local_km(
            lat[:, -1:], lon[:, -1:], lat[:, -1 - self.hours :], lon[:, -1 - self.hours :]
        )
        return np.stack([east.mean(1), north.mean(1)], axis=-1)

    def prior_positions(self, samples: SampleSet, steps: int) -> FloatArray:
        base = super().prior_positions(samples, steps)
        c = self.centroid_en_km(samples.hist_lat, samples.hist_lon)
        held = np.broadcast_to(c[:, None, None, :], (c.shape[0], 1, steps, 2))
        return np.concatenate([base, held], axis=1)

    def features(self, samples: SampleSet) -> FloatArray:
        lat, lon = samples.hist_lat, samples.hist_lon
        cols = []
        for back in LOOKBACKS_H:
            past_lat, past_lon = lat[:, : lat.shape[1] - back], lon[:, : lon.shape[1] - back]
            c = self.centroid_en_km(past_lat, past_lon)
            c_lat, c_lon = from_local_km(past_lat[:, -1], past_lon[:, -1], c[:, 0], c[:, 1])
            cols.append(np.log1p(haversine_km(c_lat, c_lon, lat[:, -1], lon[:, -1])))
        extra = np.nan_to_num(np.stack(cols, axis=1), nan=0.0, posinf=0.0, neginf=0.0)
        return np.concatenate([super().features(samples), extra], axis=1)


def shuttle_prior(
    fine_lat: FloatArray, fine_lon: FloatArray, steps: int
) -> tuple[FloatArray, FloatArray]:
    """The shuttle prior of fine tracks ``[S, N]`` (5-minute points, oldest first, the origin
    last): ``([S, steps, 2]`` (east, north) km from the origin, ``[S]`` match distance km).

    The period P is the lag of 1 to 4 h (:data:`SHUTTLE_MIN_LAG` to :data:`SHUTTLE_MAX_LAG`
    fine steps) at which the track's newest ``N - SHUTTLE_MAX_LAG`` points lie closest (RMS) to
    themselves P earlier; the forecast at k h is where the vessel was a whole number of periods
    earlier, ``origin + k h - ceil(k h / P) P``: a ferry on a fixed run is where it was one
    round trip ago. A vessel at rest or on a straight course matches best at the shortest lag,
    and the prior is stay-put at 1 h (the gate tells it from its back-test)."""
    east, north = to_local_km(fine_lat[:, -1:], fine_lon[:, -1:], fine_lat, fine_lon)
    e = np.stack([east, north], axis=-1)
    n = e.shape[1]
    m = n - SHUTTLE_MAX_LAG
    assert m >= SHUTTLE_MIN_LAG, f"fine track too short for the shuttle prior: {n}"
    lags = np.arange(SHUTTLE_MIN_LAG, SHUTTLE_MAX_LAG + 1)
    new = e[:, n - m :]
    d = np.stack(
        [np.sqrt(np.mean(np.sum((new - e[:, n - m - p : n - p]) ** 2, -1), 1)) for p in lags],
        axis=1,
    )
    best = np.argmin(d, axis=1)
    period = lags[best]
    k = np.arange(1, steps + 1) * (FINE_PER_HOUR)
    back = period[:, None] * np.ceil(k[None, :] / period[:, None]).astype(np.int64)
    idx = n - 1 + k[None, :] - back
    rows = np.arange(len(e))[:, None]
    return e[rows, idx], d[np.arange(len(e)), best]


#: ``home``: radius (km) within which fine points count as the same place.
HOME_RADIUS_KM = 0.5
#: ``home``: fine points per chunk of samples (bounds the pairwise distance array).
HOME_CHUNK = 512


def home_prior(
    fine_lat: FloatArray, fine_lon: FloatArray, steps: int
) -> tuple[FloatArray, FloatArray]:
    """The home prior of fine tracks ``[S, N]`` (5-minute points, the origin last): ``([S,
    steps, 2]`` (east, north) km from the origin of the vessel's home, held at every horizon,
    ``[S]`` the share of the track spent there).

    Home is the fine point with the most points of the track within :data:`HOME_RADIUS_KM`
    (the latest of equals): where the vessel sat longest in its window. A harbour craft out on a
    run goes back to its berth; a vessel at rest is at home already (stay-put); one on passage
    has no home (every point alone, the share ``1 / N``) and the prior points at where it is."""
    east, north = to_local_km(fine_lat[:, -1:], fine_lon[:, -1:], fine_lat, fine_lon)
    e = np.stack([east, north], axis=-1)
    n = e.shape[1]
    home = np.empty((len(e), 2))
    share = np.empty(len(e))
    for lo in range(0, len(e), HOME_CHUNK):
        c = e[lo : lo + HOME_CHUNK]
        near = np.linalg.norm(c[:, :, None] - c[:, None, :], axis=-1) <= HOME_RADIUS_KM
        count = near.sum(axis=2)
        best = n - 1 - np.argmax(count[:, ::-1], axis=1)
        rows = np.arange(len(c))
        home[lo : lo + len(c)] = c[rows, best]
        share[lo : lo + len(c)] = count[rows, best] / n
    return np.repeat(home[:, None, :], steps, axis=1), share


#: The fine-track priors of :class:`FineTrackPriorGate` by variant name.
FINE_PRIORS = {"shuttle": shuttle_prior, "home": home_prior}


class FifthPriorGate(CentroidGate):
    """The gate with one more prior (:meth:`prior_en_km`) and its inputs (:meth:`extra_columns`:
    its back-test, started 1, 2 and 3 h before the origin, and any scalar of its own);
    ``centroid_hours`` > 0 keeps the centroid prior too (the shipped CNN-PPO's four priors)."""

    def __init__(
        self, config: PriorGateConfig, centroid_hours: int, kind: str, extra_inputs: int
    ) -> None:
        self.centroid_hours = centroid_hours
        if centroid_hours:
            super().__init__(config, centroid_hours)
        else:
            PriorGate.__init__(self, config)
        self.n_priors += 1
        self.n_features += extra_inputs
        PriorGate.__init__(self, config, name=f"{self.name} + {kind}")

    def prior_en_km(self, samples: SampleSet, steps: int) -> FloatArray:
        """``[S, steps, 2]`` (east, north) km of the extra prior from each origin."""
        raise NotImplementedError

    def extra_columns(self, samples: SampleSet) -> list[FloatArray]:
        """The extra prior's inputs, ``[S]`` each (NaN-free after :meth:`features`)."""
        raise NotImplementedError

    def prior_positions(self, samples: SampleSet, steps: int) -> FloatArray:
        base = (
            super().prior_positions(samples, steps)
            if self.centroid_hours
            else PriorGate.prior_positions(self, samples, steps)
        )
        return np.concatenate([base, self.prior_en_km(samples, steps)[:, None]], axis=1)

    def features(self, samples: SampleSet) -> FloatArray:
        base = (
            super().features(samples) if self.centroid_hours else PriorGate.features(self, samples)
        )
        cols = np.stack(self.extra_columns(samples), axis=1)
        extra = np.nan_to_num(cols, nan=0.0, posinf=0.0, neginf=0.0)
        return np.concatenate([base, extra], axis=1)


class FineTrackPriorGate(FifthPriorGate):
    """The gate with one prior of the fine track (:data:`FINE_PRIORS`: the shuttle's round trip
    or the vessel's home), its back-test (started 1, 2 and 3 h before the origin from the fine
    track known then) and its own scalar (the shuttle's match distance, the share of the window
    spent at home) as four more inputs."""

    def __init__(self, config: PriorGateConfig, centroid_hours: int, kind: str) -> None:
        self.prior = FINE_PRIORS[kind]
        super().__init__(config, centroid_hours, kind, len(LOOKBACKS_H) + 1)

    def prior_en_km(self, samples: SampleSet, steps: int) -> FloatArray:
        assert samples.fine_lat is not None and samples.fine_lon is not None
        return self.prior(samples.fine_lat, samples.fine_lon, steps)[0]

    def extra_columns(self, samples: SampleSet) -> list[FloatArray]:
        assert samples.fine_lat is not None and samples.fine_lon is not None
        flat, flon = samples.fine_lat, samples.fine_lon
        cols = []
        for back in LOOKBACKS_H:
            cut = flat.shape[1] - back * FINE_PER_HOUR
            target, _ = self.prior(flat[:, :cut], flon[:, :cut], back)
            t_lat, t_lon = from_local_km(
                flat[:, cut - 1], flon[:, cut - 1], target[:, -1, 0], target[:, -1, 1]
            )
            cols.append(np.log1p(haversine_km(t_lat, t_lon, flat[:, -1], flon[:, -1])))
        _, own = self.prior(flat, flon, 1)
        return [*cols, np.log1p(own)]


class LanesGate(FifthPriorGate):
    """The gate with the traffic map's lane-following prior
    (:meth:`service.core.traffic_map.TrafficMap.follow_lanes`: the last hour's speed, turned onto
    the local lane axis where the map has one, constant velocity elsewhere) and its back-test
    (started 1, 2 and 3 h before the origin) as three more inputs; the map is the rotation's
    training points', out of fold for the training samples (each sample reads the map built
    without its own voyage, :func:`training.data.traffic.out_of_fold_maps`) and whole for every
    other sample set."""

    def __init__(
        self, config: PriorGateConfig, centroid_hours: int, maps: Any, train_name: str
    ) -> None:
        self.maps = maps
        self.train_name = train_name
        super().__init__(config, centroid_hours, "lanes", len(LOOKBACKS_H))

    def lanes_en_km(
        self, samples: SampleSet, lat: FloatArray, lon: FloatArray, steps: int
    ) -> FloatArray:
        """``[S, steps, 2]`` (east, north) km from each history's last point along the lanes."""
        east, north = to_local_km(lat[:, -1], lon[:, -1], lat[:, -2], lon[:, -2])
        vel = -np.stack([east, north], axis=-1)  # the last hour's move, km/h
        fold = (
            self.maps.fold_of(samples.groups)
            if samples.name == self.train_name
            else np.full(len(samples), -1)
        )
        out = np.zeros((len(samples), steps, 2))
        for k in np.unique(fold):
            rows = np.flatnonzero(fold == k)
            tmap = self.maps.full if k < 0 else self.maps.maps[int(k)]
            out[rows] = tmap.follow_lanes(lat[rows, -1], lon[rows, -1], vel[rows], steps=steps)
        return out

    def prior_en_km(self, samples: SampleSet, steps: int) -> FloatArray:
        return self.lanes_en_km(samples, samples.hist_lat, samples.hist_lon, steps)

    def extra_columns(self, samples: SampleSet) -> list[FloatArray]:
        lat, lon = samples.hist_lat, samples.hist_lon
        cols = []
        for back in LOOKBACKS_H:
            past_lat, past_lon = lat[:, : lat.shape[1] - back], lon[:, : lon.shape[1] - back]
            move = self.lanes_en_km(samples, past_lat, past_lon, back)[:, -1]
            end_lat, end_lon = from_local_km(
                past_lat[:, -1], past_lon[:, -1], move[:, 0], move[:, 1]
            )
            cols.append(np.log1p(haversine_km(end_lat, end_lon, lat[:, -1], lon[:, -1])))
        return cols


class PathGate(PriorGate):
    """The gate with the 10 h and 3 h path length (km/h along the hourly track) as inputs."""

    n_features = PriorGate.n_features + 2

    def features(self, samples: SampleSet) -> FloatArray:
        lat, lon = samples.hist_lat, samples.hist_lon
        seg = haversine_km(lat[:, :-1], lon[:, :-1], lat[:, 1:], lon[:, 1:])
        extra = np.stack([np.log1p(seg.sum(1) / seg.shape[1]), np.log1p(seg[:, -3:].sum(1) / 3)], 1)
        return np.concatenate([super().features(samples), extra], axis=1)


class DensityGate(PriorGate):
    """The gate with log1p of the number of other vessels reporting nearby as an input; the
    counts of each sample set are looked up by its name (:func:`traffic_density`)."""

    n_features = PriorGate.n_features + 1

    def __init__(self, config: PriorGateConfig, density: dict[str, FloatArray]) -> None:
        super().__init__(config, name="prior gate + density")
        self.density = density

    def features(self, samples: SampleSet) -> FloatArray:
        extra = np.log1p(self.density[samples.name])[:, None]
        return np.concatenate([super().features(samples), extra], axis=1)


class RawReports:
    """A raw tracktable file's reports sorted by time, for :meth:`count_near`."""

    def __init__(self, path: Path) -> None:
        frame = read_file("tracktable", path).drop_nulls(["t_s", "lat", "lon"]).sort("t_s")
        self.t_s = frame["t_s"].to_numpy().astype(np.float64)
        self.lat = frame["lat"].to_numpy()
        self.lon = frame["lon"].to_numpy()
        self.mmsi = frame["mmsi"].to_numpy()

    def count_near(self, t_s: float, lat: float, lon: float, mmsi: int) -> int:
        """Other MMSIs with a report within the radius in the look-back before ``t_s``."""
        a, b = np.searchsorted(self.t_s, [t_s - DENSITY_WINDOW_S, t_s], side="right")
        d = haversine_km(lat, lon, self.lat[a:b], self.lon[a:b])
        near = self.mmsi[a:b][(d < DENSITY_RADIUS_KM) & (self.mmsi[a:b] != mmsi)]
        return int(np.unique(near).size)


@functools.cache
def raw_reports() -> dict[str, RawReports]:
    """Every tracktable file's :class:`RawReports`, read once for all rotations."""
    return {p.stem: RawReports(p) for p in tracktable_paths()}


def traffic_density(
    raw: dict[str, RawReports], files: list[str], t_s: FloatArray, lat: FloatArray,
    lon: FloatArray, mmsi: npt.NDArray[np.int64],
) -> FloatArray:  # fmt: skip
    """``[S]`` :meth:`RawReports.count_near` of each origin, in the file it comes from."""
    return np.array(
        [
            raw[f].count_near(t, a, o, m)
            for f, t, a, o, m in zip(files, t_s, lat, lon, mmsi, strict=True)
        ],
        np.float64,
    )


def make_gate(
    variant: str,
    seed: int,
    kalman_q: float,
    density: dict[str, FloatArray] | None = None,
    maps: Any = None,
    train_name: str = "train",
) -> PriorGate:
    """The named variant (:data:`VARIANTS`) at ``seed`` (``density``: the counts of each sample
    set, for ``density``)."""
    config = PriorGateConfig(seed=seed)
    if variant == "gate":
        return PriorGate(config)
    if variant == "path":
        return PathGate(config, name="prior gate + path")
    if variant == "density":
        assert density is not None, "the density variant needs the counts"
        return DensityGate(config, density)
    if variant.endswith("lanes"):
        assert maps is not None, "the lanes variant needs the rotation's traffic maps"
        hours = variant.removesuffix("lanes").removesuffix("+").removeprefix("centroid")
        return LanesGate(config, int(hours or 0), maps, train_name)
    for kind in FINE_PRIORS:
        if variant.endswith(kind):
            hours = variant.removesuffix(kind).removesuffix("+").removeprefix("centroid")
            return FineTrackPriorGate(config, int(hours or 0), kind)
    if variant.startswith("centroid"):
        return CentroidGate(config, int(variant.removeprefix("centroid")))
    return ExtraPriorGate(config, variant, kalman_q)


def rmse_km(lat: FloatArray, lon: FloatArray, samples: SampleSet) -> list[float]:
    """Per-horizon RMSE (km) against the judged truth."""
    d = haversine_km(lat, lon, samples.true_lat, samples.true_lon)
    return [float(x) for x in np.sqrt(np.mean(d**2, axis=0))]


def gate_variants(rot_dir: Path, seeds: list[int], variants: list[str]) -> dict[str, Any]:
    """Part 1 for one rotation: per variant the RMSE at each seed and their mean."""
    judged = load_judged(rot_dir / "judged.pkl")
    ds = load_dataset(rot_dir / "dataset")
    train_pts = ds.points.filter(pl.col("split") == "train")
    train = Windows.concat([make_windows(train_pts, offset_min=o) for o in TRAIN_OFFSETS_MIN])
    train_samples = SampleSet.from_windows("train", train, MAX_HORIZON_H, train_pts)
    kalman = KalmanCV()
    kalman.fit(train)
    out: dict[str, Any] = {"n_samples": len(judged.samples), "kalman_q": kalman.q, "variants": {}}
    density = None
    if "density" in variants:
        raw = raw_reports()
        w = train.subset(complete_windows(train, MAX_HORIZON_H))
        s = judged.samples
        held_out = rot_dir.name.split("-", 1)[1]
        density = {
            train_samples.name: traffic_density(
                raw, window_sources(w, ds.voyages).tolist(), w.t_s[:, ORIGIN],
                train_samples.hist_lat[:, -1], train_samples.hist_lon[:, -1], w.mmsi,
            ),
            s.name: traffic_density(
                raw, [held_out] * len(s), judged.origin_t_s, s.hist_lat[:, -1],
                s.hist_lon[:, -1], np.array([t.mmsi for t in judged.tracks], np.int64),
            ),
        }  # fmt: skip
        out["density_mean"] = {k: float(v.mean()) for k, v in density.items()}
    maps = None
    if any(v.endswith("lanes") for v in variants):
        from training.data.traffic import out_of_fold_maps

        maps = out_of_fold_maps(train_pts, n_folds=5, seed=0)
    for variant in variants:
        rows = []
        for seed in seeds:
            gate = make_gate(variant, seed, kalman.q, density, maps, train_samples.name)
            gate.fit_samples(train_samples)
            rows.append(
                rmse_km(*gate.predict_samples(judged.samples, MAX_HORIZON_H), judged.samples)
            )
        out["variants"][variant] = {"by_seed": rows, "mean": np.mean(rows, axis=0).tolist()}
        print(f"  {variant}: mean {np.round(np.mean(rows, axis=0), 2).tolist()}", flush=True)
    return out


def breakdown(rot_dir: Path) -> dict[str, Any]:
    """Part 2 for one rotation: RMSE per motion class of the methods whose forecasts are here."""
    s = load_judged(rot_dir / "judged.pkl").samples
    assert s.lead_lat is not None and s.lead_lon is not None
    files = {
        "stay-put": rot_dir / "forecasts-stay-put.npz",
        "constant velocity": rot_dir / "forecasts-constant-velocity.npz",
        "prior gate (seed 0)": rot_dir / "forecasts-prior-gate.npz",
        **{
            f"CNN-PPO seed {p.stem.rsplit('-', 1)[1]}": p
            for p in sorted((rot_dir / "forecasts").glob("cnn-ppo-seed-*.npz"))
        },
    }
    errors = {}
    for name, path in files.items():
        if path.is_file():
            f = np.load(path)
            errors[name] = haversine_km(f["lat"], f["lon"], s.true_lat, s.true_lon)
    last = haversine_km(s.hist_lat[:, -2], s.hist_lon[:, -2], s.hist_lat[:, -1], s.hist_lon[:, -1])
    fix_kn, _ = fix_velocity(
        s.hist_lat[:, -1], s.hist_lon[:, -1], s.lead_lat[:, 0], s.lead_lon[:, 0]
    )
    fix_kmh = fix_kn * 1.852
    classes = []
    for label, (lo, hi), (vlo, vhi) in CLASSES:
        m = (last >= lo) & (last < hi) & (fix_kmh >= vlo) & (fix_kmh < vhi)
        classes.append(
            {
                "class": label,
                "n": int(m.sum()),
                "rmse_km": {
                    n: np.sqrt(np.mean(e[m] ** 2, axis=0)).tolist() for n, e in errors.items()
                }
                if m.any()
                else {},
            }
        )
    return {"n_samples": len(s), "classes": classes}


def _cells(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The report."""
    lines = [
        "# Prior-gate variants and where the CNN-PPO loses (issue 8)",
        "",
        f"`{doc['command']}` ({doc['created_at']}, {doc['seconds']:.0f} s). Every gate is "
        "fitted as `training.evaluation.cross_region` fits the prior gate, on the rotation's "
        "training part with its own voyage-level early stopping, and scored on the judged "
        "replay of the rotation's test part; the variants are described in the program's "
        "docstring.",
        "",
        "## Gate variants (judged RMSE km 1 / 2 / 3 / 4 h, mean over seeds "
        f"{doc['seeds']}; change against the gate)",
        "",
        "| rotation | variant | mean RMSE km | change | per seed |",
        "| --- | --- | --- | --- | --- |",
    ]
    for rot, r in doc["rotations"].items():
        base = np.array(r["variants"]["gate"]["mean"])
        for variant, v in r["variants"].items():
            change = (np.array(v["mean"]) / base - 1) * 100
            seeds = "; ".join(_cells(row) for row in v["by_seed"])
            lines.append(
                f"| {rot} | {variant} | {_cells(v['mean'])} | "
                + " / ".join(f"{c:+.1f} %" for c in change)
                + f" | {seeds} |"
            )
    lines += [
        "",
        "Kalman process noise (km^2/h^3, tuned on each rotation's training windows): "
        + ", ".join(f"{rot} {r['kalman_q']:.3g}" for rot, r in doc["rotations"].items())
        + ".",
        "",
        "## Where the CNN-PPO loses to stay-put (judged RMSE km 1 / 2 / 3 / 4 h by motion class)",
        "",
        "| rotation | class | forecasts | " + " | ".join(doc["breakdown_methods"]) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in doc["breakdown_methods"]) + " |",
    ]
    for rot, b in doc["breakdown"].items():
        for c in b["classes"]:
            cells = [
                _cells(c["rmse_km"][n]) if n in c["rmse_km"] else "-"
                for n in doc["breakdown_methods"]
            ]
            lines.append(f"| {rot} | {c['class']} | {c['n']} | " + " | ".join(cells) + " |")
    if doc.get("conclusion"):
        lines += ["", "## What this says", "", doc["conclusion"]]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT / "var" / "rot")
    parser.add_argument("--seeds", default="0,3,6")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "gate-variants")
    parser.add_argument("--conclusion", default="")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    unknown = set(variants) - set(VARIANTS)
    if unknown or "gate" not in variants:
        raise SystemExit(f"--variants must include 'gate' and name only {VARIANTS}")
    rotations = sorted(p for p in args.root.iterdir() if (p / "judged.pkl").is_file())
    if not rotations:
        raise SystemExit(f"no rotations under {args.root}: run training.evaluation.cross_region")
    start = time.perf_counter()
    doc: dict[str, Any] = {
        "command": shlex.join(
            [
                "python",
                "benchmarks/bench_gate_variants.py",
                *(sys.argv[1:] if argv is None else argv),
            ]
        ),
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "seeds": seeds,
        "rotations": {},
        "breakdown": {},
    }
    for rot_dir in rotations:
        print(rot_dir.name, flush=True)
        doc["rotations"][rot_dir.name] = gate_variants(rot_dir, seeds, variants)
        doc["breakdown"][rot_dir.name] = breakdown(rot_dir)
    methods: list[str] = []
    for b in doc["breakdown"].values():
        for c in b["classes"]:
            methods += [n for n in c["rmse_km"] if n not in methods]
    doc["breakdown_methods"] = methods
    doc["seconds"] = time.perf_counter() - start
    doc["conclusion"] = args.conclusion
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    write_markdown(doc, args.out.with_suffix(".md"))
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
