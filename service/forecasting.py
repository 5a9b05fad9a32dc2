"""Forecasts from stored windows: the CNN-PPO rollout, or a named kinematic fallback.

For each vessel the stored window becomes the hourly history anchored at its latest fix
(:func:`service.core.resample.hourly_history`). A vessel whose continuous track covers the model's
``history_steps`` hours is rolled out by the actor (:func:`service.core.rollout.rollout`, the same
loop
``vts evaluate`` uses), all such vessels of a request together: one ONNX Runtime call per forecast
step for the whole batch, never a loop over vessels. Every other vessel gets a named fallback, in
this order of preference:

- ``constant-velocity``: the last hour's displacement repeated (needs 1 h of continuous track),
  unless the vessel's own last 1-3 h say stay-put has been closer
  (:func:`service.core.kinematics.stay_put_backtests_better`: a shuttle, a vessel that stopped);
  then ``stay-put``;
- ``dead-reckoning``: great-circle motion at the latest fix's SOG and COG;
- ``stay-put``: the latest position held.

A forecast's ``origin`` is the vessel's latest accepted fix and point ``k`` is at ``origin + k h``.
Every point carries ``radius90_km`` (:mod:`service.core.uncertainty`): the conformal radius of the
model sidecar's table for its method, horizon and the vessel's situation, or the conservative 30 kn
bound where the sidecar has no table (or no model is loaded).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt

from service.core.ais import (
    HISTORY_SLACK_S,
    HISTORY_STEPS,
    MAX_HORIZON_H,
    METERS_PER_NM,
    STEP_S,
    VOYAGE_GAP_S,
)
from service.core.features import FeatureConfig
from service.core.geodesy import FloatArray, haversine_km, unwrap_lon_deg, wrap_lon_deg
from service.core.kinematics import (
    constant_velocity,
    dead_reckoning,
    stay_put,
    stay_put_backtests_better,
)
from service.core.resample import HourlyHistory, continuous_since_s, hourly_history
from service.core.rollout import rollout, rollout_fine
from service.core.state import FINE_POINTS, FINE_STEP_S, fine_track
from service.core.uncertainty import RadiusCalibration, radius90_km, situation_of
from service.window_store import Track


class Method(StrEnum):
    """What produced a forecast (the API's ``method``)."""

    CNN_PPO = "cnn-ppo"
    CONSTANT_VELOCITY = "constant-velocity"
    DEAD_RECKONING = "dead-reckoning"
    STAY_PUT = "stay-put"


class ServingPolicy(Protocol):
    """What forecasting needs of a model (``service.predictor.OnnxPolicy`` is one)."""

    @property
    def feature_config(self) -> FeatureConfig:
        """The feature configuration the states are built with."""
        ...

    @property
    def version(self) -> str:
        """The model version reported with each forecast."""
        ...

    def __call__(self, maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Actions ``[B, 2]`` for states ``[B, C, N, N]``."""
        ...


@dataclass(frozen=True, slots=True)
class ForecastPoint:
    """One forecast position, ``horizon_h`` hours after the origin."""

    horizon_h: int
    t_s: float
    lat_deg: float
    lon_deg: float
    radius90_km: float
    """Distance from the point within which the true position falls with 90 % probability."""


@dataclass(frozen=True, slots=True)
class Forecast:
    """A vessel's forecast: where it will be 1..horizon hours after its latest fix."""

    mmsi: int
    method: Method
    model_version: str | None
    """The model's version for ``cnn-ppo``; None for a kinematic fallback."""
    origin_t_s: float
    origin_lat_deg: float
    origin_lon_deg: float
    points: tuple[ForecastPoint, ...]
    history_h: int
    """Whole hours of continuous track behind the origin (at most the model's history)."""


def validate_horizon(horizon_h: int) -> int:
    """``horizon_h`` if it is 1..MAX_HORIZON_H, else ValueError."""
    if not 1 <= horizon_h <= MAX_HORIZON_H:
        raise ValueError(f"horizon_h must be within 1..{MAX_HORIZON_H}, got {horizon_h}")
    return horizon_h


def history_of(track: Track, *, history_steps: int = HISTORY_STEPS) -> HourlyHistory:
    """The hourly history anchored at a stored window's latest fix."""
    return hourly_history(track.t_s, track.lat_deg, track.lon_deg, steps=history_steps)


#: Up to this many tracks the per-track function is cheaper than the vectorised pass (a lone
#: forecast: about 0.02 ms against 0.19 ms); both give the same bits.
_PER_TRACK_MAX: Final = 4

#: Composite search keys ``vessel * 2**33 + t_s`` are exact in float64 for whole-second times
#: below 2**32 and up to 2**20 vessels.
_KEY_STRIDE: Final = float(2**33)


@dataclass(frozen=True)
class HourlyHistories:
    """:class:`service.core.resample.HourlyHistory` of many vessels as arrays ``[B, S + 1]``."""

    t_s: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    history_h: npt.NDArray[np.int64]
    """``[B]`` whole hours of continuous track behind each origin."""


@dataclass(frozen=True)
class _Packed:
    """Many tracks' fixes concatenated (vessel-major, each sorted by time)."""

    t_s: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    vessel: npt.NDArray[np.int64]
    starts: npt.NDArray[np.int64]
    ends: npt.NDArray[np.int64]


def _pack(tracks: Sequence[Track]) -> _Packed | None:
    """The tracks concatenated, or None where the vectorised passes do not apply (a handful of
    tracks, where the per-track functions are cheaper; too many vessels; times that are not
    whole seconds in ``[0, 2**32)``)."""
    b = len(tracks)
    if b <= _PER_TRACK_MAX or b >= 2**20:
        return None
    t = np.concatenate([tr.t_s for tr in tracks])
    if not bool(np.all(t >= 0) and np.all(t < 2**32) and np.all(t == np.floor(t))):
        return None
    counts = np.array([len(tr) for tr in tracks], np.int64)
    ends = np.cumsum(counts)
    return _Packed(
        t_s=t,
        lat_deg=np.concatenate([tr.lat_deg for tr in tracks]),
        lon_deg=np.concatenate([tr.lon_deg for tr in tracks]),
        vessel=np.repeat(np.arange(b), counts),
        starts=ends - counts,
        ends=ends,
    )


def _interp_rows(packed: _Packed, tq: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`service.core.resample.interp_track` of each packed track at its row of query
    times ``tq`` ``[B, Q]``: longitude unwrapped per track (only where a step reaches 180 deg),
    clamped linear interpolation with ``np.interp``'s formula, so bit-for-bit the per-track
    results (tests pin that); one pass for all tracks instead of a thousand small calls."""
    b, q = tq.shape
    tk, latk, vk = packed.t_s, packed.lat_deg, packed.vessel
    k_start, k_end = packed.starts, packed.ends
    lonk = packed.lon_deg.copy()
    step = np.abs(np.diff(lonk)) >= 180.0
    step &= vk[1:] == vk[:-1]
    for v in np.unique(vk[1:][step]):
        seg = slice(int(k_start[v]), int(k_end[v]))
        lonk[seg] = unwrap_lon_deg(lonk[seg])
    keys = vk * _KEY_STRIDE + tk
    query = np.arange(b)[:, None] * _KEY_STRIDE + tq
    j = np.searchsorted(keys, query.ravel(), side="right").reshape(b, q) - 1
    below = j < k_start[:, None]
    above = j >= k_end[:, None] - 1
    inside = ~(below | above)
    jm = np.where(inside, j, k_start[:, None])
    jn = np.where(inside, j + 1, k_start[:, None])

    t_m = tk[jm]
    span, since = tk[jn] - t_m, tq - t_m

    def interp(values: FloatArray) -> FloatArray:
        v_m = values[jm]
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = (values[jn] - v_m) / span
            out = slope * since + v_m
        out = np.where(below, values[k_start][:, None], out)
        return np.asarray(np.where(above, values[k_end - 1][:, None], out), np.float64)

    return interp(latk), wrap_lon_deg(interp(lonk))


def hourly_histories(
    tracks: Sequence[Track], *, steps: int = HISTORY_STEPS, max_gap_s: float = VOYAGE_GAP_S
) -> HourlyHistories:
    """:func:`service.core.resample.hourly_history` of every track, in one vectorised pass.

    The same arithmetic as the per-track function (continuity from the last gap above
    ``max_gap_s``, clamped linear interpolation with ``np.interp``'s formula, longitude unwrapped
    where a step reaches 180 deg), so the results are bit-for-bit identical (a test pins that);
    only the per-call overhead of a thousand small numpy calls is gone. Tracks whose times are
    not whole seconds in ``[0, 2**32)`` take the per-track function.
    """
    return _hourly_histories(tracks, _pack(tracks), steps=steps, max_gap_s=max_gap_s)


def _hourly_histories(
    tracks: Sequence[Track], packed: _Packed | None, *, steps: int, max_gap_s: float = VOYAGE_GAP_S
) -> HourlyHistories:
    """:func:`hourly_histories` of tracks already packed (:func:`_pack`)."""
    b = len(tracks)
    offsets = np.arange(steps, -1, -1, dtype=np.float64)
    if b == 0:
        empty = np.empty((0, steps + 1))
        return HourlyHistories(empty, empty, empty, np.empty(0, np.int64))
    if packed is None:
        per = [history_of(tr, history_steps=steps) for tr in tracks]
        return HourlyHistories(
            np.stack([h.t_s for h in per]),
            np.stack([h.lat_deg for h in per]),
            np.stack([h.lon_deg for h in per]),
            np.array([h.history_h for h in per], np.int64),
        )
    t, starts, ends, vessel = packed.t_s, packed.starts, packed.ends, packed.vessel
    # Continuous since the first fix after the last gap (service.core.resample.continuous_since_s).
    after_gap = np.full(t.size, -1, np.int64)
    gap = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    gap = gap[np.isin(gap, starts, invert=True)]
    after_gap[gap] = gap
    since_idx = np.maximum(np.maximum.reduceat(after_gap, starts), starts)
    since = t[since_idx]
    t_last = t[ends - 1]
    history_h = np.minimum(
        steps, np.floor((t_last - since + HISTORY_SLACK_S) / STEP_S + 1e-9)
    ).astype(np.int64)
    tq = t_last[:, None] - STEP_S * offsets[None, :]
    keep = np.arange(t.size) >= since_idx[vessel]
    vk = vessel[keep]
    kept = np.bincount(vk, minlength=b)
    k_end = np.cumsum(kept)
    kept_tracks = _Packed(
        t[keep], packed.lat_deg[keep], packed.lon_deg[keep], vk, k_end - kept, k_end
    )
    lat, lon = _interp_rows(kept_tracks, tq)
    return HourlyHistories(tq, lat, lon, history_h)


def fine_tracks(
    tracks: Sequence[Track], packed: _Packed | None = None
) -> tuple[FloatArray, FloatArray]:
    """``[B, FINE_POINTS]`` :func:`service.core.state.fine_track` of every track (the gated
    model's 5-minute track), in one vectorised pass where :func:`_pack` allows, bit-for-bit the
    per-track function's positions (a test pins that). ``packed``: the tracks already packed."""
    packed = packed if packed is not None else _pack(tracks)
    if packed is None:
        fine = [fine_track(tr.t_s, tr.lat_deg, tr.lon_deg) for tr in tracks]
        return np.stack([f[0] for f in fine]), np.stack([f[1] for f in fine])
    t_last = packed.t_s[packed.ends - 1]
    back = np.arange(FINE_POINTS - 1, -1, -1, dtype=np.float64)
    return _interp_rows(packed, t_last[:, None] - FINE_STEP_S * back[None, :])


def fallback_method(track: Track, history_h: int) -> Method:
    """The kinematic fallback for a vessel with ``history_h`` hours of continuous track (before
    :func:`forecast_tracks` turns constant velocity into stay-put where the back-test says so)."""
    if history_h >= 1:
        return Method.CONSTANT_VELOCITY
    if np.isfinite(track.sog_kn[-1]) and np.isfinite(track.cog_deg[-1]):
        return Method.DEAD_RECKONING
    return Method.STAY_PUT


def _timed(
    policy: Callable[..., npt.NDArray[np.float32]], observe_s: Callable[[float], None] | None
) -> Callable[..., npt.NDArray[np.float32]]:
    if observe_s is None:
        return policy

    def call(*inputs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        start = time.perf_counter()
        out = policy(*inputs)
        observe_s(time.perf_counter() - start)
        return out

    return call


def _rollout_model(
    policy: ServingPolicy,
    tracks: Sequence[Track],
    lat_h: FloatArray,
    lon_h: FloatArray,
    horizon_h: int,
    observe_s: Callable[[float], None] | None,
    packed: _Packed | None = None,
) -> tuple[FloatArray, FloatArray]:
    """The model's rollout for windows with its full history; a gated actor (a sidecar with
    ``state_input``) also gets each vessel's state vector and priors from its fine track
    (:mod:`service.core.state`, the function training uses). ``packed``: these tracks packed
    (:func:`_pack`), if they are already."""
    config = policy.feature_config
    act = getattr(policy, "act", None)
    if getattr(policy, "state_input", None) is None or act is None:
        return rollout(lat_h, lon_h, _timed(policy, observe_s), config, horizon_h)
    fine_lat, fine_lon = fine_tracks(tracks, packed)
    # A model retrained with the traffic map reads its patches at each rolled step's origin.
    patches = getattr(policy, "map_patches", None) if getattr(policy, "map_channels", 0) else None
    return rollout_fine(
        lat_h,
        lon_h,
        fine_lat,
        fine_lon,
        np.array([tr.sog_kn[-1] for tr in tracks]),
        np.array([tr.cog_deg[-1] for tr in tracks]),
        _timed(act, observe_s),
        config,
        horizon_h,
        patches,
    )


def speed_hint_kn(track: Track) -> float:
    """The latest reported SOG, else the mean speed over the track's last continuous stretch
    (the radius's speed for a vessel with under an hour of track); NaN when neither exists."""
    if np.isfinite(track.sog_kn[-1]):
        return float(track.sog_kn[-1])
    t = track.t_s
    since = int(np.searchsorted(t, continuous_since_s(t)))
    span_s = float(t[-1] - t[since])
    if span_s < 60.0:
        return float("nan")
    km = haversine_km(
        track.lat_deg[since], track.lon_deg[since], track.lat_deg[-1], track.lon_deg[-1]
    )
    return float(km / (span_s / STEP_S) / (METERS_PER_NM / 1000.0))


def calibration_of(policy: ServingPolicy | None) -> RadiusCalibration | None:
    """The radius table of the policy's sidecar (``policy.card.calibration``), if it has one."""
    card = getattr(policy, "card", None)
    table = getattr(card, "calibration", None)
    return table if isinstance(table, RadiusCalibration) else None


@dataclass(frozen=True)
class ForecastArrays:
    """The forecasts of a batch of windows as arrays: what the forecast cache serialises
    directly, without a Forecast and four ForecastPoints per vessel."""

    tracks: Sequence[Track]
    methods: list[Method]
    version: str | None
    """The model version (for the ``cnn-ppo`` forecasts)."""
    lat_deg: FloatArray
    """``[B, H]`` the position ``k + 1`` hours after each origin."""
    lon_deg: FloatArray
    radius90_km: FloatArray
    history_h: list[int]

    @property
    def horizon_h(self) -> int:
        """Hours ahead (H)."""
        return int(self.lat_deg.shape[1])

    def forecasts(self) -> list[Forecast]:
        """The :class:`Forecast` objects."""
        # Python floats once per array (tolist), not one float() per element.
        lat_l, lon_l = self.lat_deg.tolist(), self.lon_deg.tolist()
        radius_l = self.radius90_km.tolist()
        ahead = [(k + 1, (k + 1) * STEP_S) for k in range(self.horizon_h)]
        out: list[Forecast] = []
        for i, track in enumerate(self.tracks):
            t0 = float(track.t_s[-1])
            lat_i, lon_i, radius_i = lat_l[i], lon_l[i], radius_l[i]
            method = self.methods[i]
            out.append(
                Forecast(
                    mmsi=track.mmsi,
                    method=method,
                    model_version=self.version if method is Method.CNN_PPO else None,
                    origin_t_s=t0,
                    origin_lat_deg=float(track.lat_deg[-1]),
                    origin_lon_deg=float(track.lon_deg[-1]),
                    points=tuple(
                        ForecastPoint(
                            horizon_h=h,
                            t_s=t0 + dt,
                            lat_deg=lat_i[k],
                            lon_deg=lon_i[k],
                            radius90_km=radius_i[k],
                        )
                        for k, (h, dt) in enumerate(ahead)
                    ),
                    history_h=self.history_h[i],
                )
            )
        return out


def forecast_arrays(
    *,
    tracks: Sequence[Track],
    policy: ServingPolicy | None,
    horizon_h: int = MAX_HORIZON_H,
    observe_inference_s: Callable[[float], None] | None = None,
    calibration: RadiusCalibration | None = None,
    radius_multiplier: FloatArray | None = None,
) -> ForecastArrays:
    """:func:`forecast_tracks` as arrays (:class:`ForecastArrays`), in the order given.

    Args:
        tracks: stored windows (each with at least one fix).
        policy: the model; None serves fallbacks only (model not loaded).
        horizon_h: hours ahead, 1..4.
        observe_inference_s: called with the seconds of each batched policy call (metrics).
        calibration: the ``radius90_km`` table; default: the policy sidecar's
            (:func:`calibration_of`).
        radius_multiplier: per horizon, what the live recalibration
            (:mod:`service.recalibration`) scales the table's radii by; None: as calibrated.
    """
    validate_horizon(horizon_h)
    steps = policy.feature_config.history_steps if policy is not None else HISTORY_STEPS
    packed = _pack(tracks)
    hist = _hourly_histories(tracks, packed, steps=steps)
    history_h = hist.history_h.tolist()
    methods = [
        Method.CNN_PPO if policy is not None and h >= steps else fallback_method(track, h)
        for track, h in zip(tracks, history_h, strict=True)
    ]
    short = [i for i, m in enumerate(methods) if m is Method.CONSTANT_VELOCITY]
    if short:
        at_rest = stay_put_backtests_better(
            hist.lat_deg[short], hist.lon_deg[short], hist.history_h[short]
        )
        for i, rest in zip(short, at_rest.tolist(), strict=True):
            if rest:
                methods[i] = Method.STAY_PUT
    b = len(tracks)
    lat_out = np.empty((b, horizon_h))
    lon_out = np.empty((b, horizon_h))
    radius_out = np.empty((b, horizon_h))
    table = calibration if calibration is not None else calibration_of(policy)
    for method in Method:
        idx = [i for i, m in enumerate(methods) if m is method]
        if not idx:
            continue
        every = len(idx) == b
        lat_h = hist.lat_deg if every else hist.lat_deg[idx]
        lon_h = hist.lon_deg if every else hist.lon_deg[idx]
        lat_k: FloatArray
        lon_k: FloatArray
        if method is Method.CNN_PPO:
            assert policy is not None
            chosen = tracks if every else [tracks[i] for i in idx]
            lat_k, lon_k = _rollout_model(
                policy,
                chosen,
                lat_h,
                lon_h,
                horizon_h,
                observe_inference_s,
                packed if every else None,
            )
        elif method is Method.CONSTANT_VELOCITY:
            lat_k, lon_k = constant_velocity(lat_h, lon_h, horizon_h)
        elif method is Method.DEAD_RECKONING:
            sog = np.array([tracks[i].sog_kn[-1] for i in idx])
            cog = np.array([tracks[i].cog_deg[-1] for i in idx])
            lat_k, lon_k = dead_reckoning(lat_h[:, -1], lon_h[:, -1], sog, cog, horizon_h)
        else:
            lat_k, lon_k = stay_put(lat_h[:, -1], lon_h[:, -1], horizon_h)
        lat_out[idx], lon_out[idx] = lat_k, lon_k
        situation = situation_of(
            lat_h,
            lon_h,
            hist.history_h if every else hist.history_h[idx],
            # Only read for vessels with under an hour of track (situation_of).
            np.array([speed_hint_kn(tracks[i]) if history_h[i] < 1 else np.nan for i in idx]),
        )
        radius_out[idx] = radius90_km(
            table,
            method.value,
            situation,
            lat_k,
            lon_k,
            lat_h[:, -1],
            lon_h[:, -1],
            multiplier=radius_multiplier,
        )
    return ForecastArrays(
        tracks=tracks,
        methods=methods,
        version=policy.version if policy is not None else None,
        lat_deg=lat_out,
        lon_deg=lon_out,
        radius90_km=radius_out,
        history_h=history_h,
    )


def forecast_tracks(
    *,
    tracks: Sequence[Track],
    policy: ServingPolicy | None,
    horizon_h: int = MAX_HORIZON_H,
    observe_inference_s: Callable[[float], None] | None = None,
    calibration: RadiusCalibration | None = None,
) -> list[Forecast]:
    """Forecasts for stored windows, in the order given (the arguments of
    :func:`forecast_arrays`, whose arrays these are)."""
    return forecast_arrays(
        tracks=tracks,
        policy=policy,
        horizon_h=horizon_h,
        observe_inference_s=observe_inference_s,
        calibration=calibration,
    ).forecasts()
