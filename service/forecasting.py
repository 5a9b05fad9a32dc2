"""Forecasts from stored windows: the CNN-PPO rollout, or a named kinematic fallback.

For each vessel the stored window becomes the hourly history anchored at its latest fix
(:func:`service.resample.hourly_history`). A vessel whose continuous track covers the model's
``history_steps`` hours is rolled out by the actor (:func:`service.rollout.rollout`, the same loop
``vts evaluate`` uses), all such vessels of a request together: one ONNX Runtime call per forecast
step for the whole batch, never a loop over vessels. Every other vessel gets a named fallback, in
this order of preference:

- ``constant-velocity``: the last hour's displacement repeated (needs 1 h of continuous track);
- ``dead-reckoning``: great-circle motion at the latest fix's SOG and COG;
- ``stay-put``: the latest position held.

A forecast's ``origin`` is the vessel's latest accepted fix and point ``k`` is at ``origin + k h``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np
import numpy.typing as npt

from service.ais import HISTORY_STEPS, MAX_HORIZON_H, STEP_S
from service.features import FeatureConfig
from service.geodesy import FloatArray
from service.kinematics import constant_velocity, dead_reckoning, stay_put
from service.resample import HourlyHistory, hourly_history
from service.rollout import rollout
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


def fallback_method(track: Track, history: HourlyHistory) -> Method:
    """The kinematic fallback a vessel gets when the model cannot be used."""
    if history.history_h >= 1:
        return Method.CONSTANT_VELOCITY
    if np.isfinite(track.sog_kn[-1]) and np.isfinite(track.cog_deg[-1]):
        return Method.DEAD_RECKONING
    return Method.STAY_PUT


def _timed(
    policy: ServingPolicy, observe_s: Callable[[float], None] | None
) -> Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float32]]:
    if observe_s is None:
        return policy

    def call(maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        start = time.perf_counter()
        out = policy(maps)
        observe_s(time.perf_counter() - start)
        return out

    return call


def forecast_tracks(
    *,
    tracks: Sequence[Track],
    policy: ServingPolicy | None,
    horizon_h: int = MAX_HORIZON_H,
    observe_inference_s: Callable[[float], None] | None = None,
) -> list[Forecast]:
    """Forecasts for stored windows, in the order given.

    Args:
        tracks: stored windows (each with at least one fix).
        policy: the model; None serves fallbacks only (model not loaded).
        horizon_h: hours ahead, 1..4.
        observe_inference_s: called with the seconds of each batched policy call (metrics).
    """
    validate_horizon(horizon_h)
    steps = policy.feature_config.history_steps if policy is not None else HISTORY_STEPS
    histories = [history_of(t, history_steps=steps) for t in tracks]
    methods = [
        Method.CNN_PPO if policy is not None and h.history_h >= steps else fallback_method(track, h)
        for track, h in zip(tracks, histories, strict=True)
    ]
    lat_out = np.empty((len(tracks), horizon_h))
    lon_out = np.empty((len(tracks), horizon_h))
    for method in Method:
        idx = [i for i, m in enumerate(methods) if m is method]
        if not idx:
            continue
        lat_h = np.stack([histories[i].lat_deg for i in idx])
        lon_h = np.stack([histories[i].lon_deg for i in idx])
        lat_k: FloatArray
        lon_k: FloatArray
        if method is Method.CNN_PPO:
            assert policy is not None
            lat_k, lon_k = rollout(
                lat_h, lon_h, _timed(policy, observe_inference_s), policy.feature_config, horizon_h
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
    version = policy.version if policy is not None else None
    out: list[Forecast] = []
    for i, track in enumerate(tracks):
        t0 = float(track.t_s[-1])
        out.append(
            Forecast(
                mmsi=track.mmsi,
                method=methods[i],
                model_version=version if methods[i] is Method.CNN_PPO else None,
                origin_t_s=t0,
                origin_lat_deg=float(track.lat_deg[-1]),
                origin_lon_deg=float(track.lon_deg[-1]),
                points=tuple(
                    ForecastPoint(
                        horizon_h=k + 1,
                        t_s=t0 + (k + 1) * STEP_S,
                        lat_deg=float(lat_out[i, k]),
                        lon_deg=float(lon_out[i, k]),
                    )
                    for k in range(horizon_h)
                ),
                history_h=histories[i].history_h,
            )
        )
    return out
