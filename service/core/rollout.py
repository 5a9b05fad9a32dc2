"""Autoregressive multi-hour forecasts: each predicted hourly position is fed back into the window.

The same loop serves the online forecasts (ONNX Runtime policy) and the offline evaluation
(PyTorch or ONNX policy), so a forecast from ``vts evaluate`` and one from the API agree for the
same history.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from service.core.features import FeatureBatch, FeatureConfig, build_features, decode_action
from service.core.geodesy import FloatArray, from_local_km

#: A policy maps states ``[B, C, N, N]`` float32 to deterministic actions ``[B, 2]`` (km, frame).
Policy = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.floating]]


def step_positions(
    lat_deg: FloatArray, lon_deg: FloatArray, move_en_km: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Positions reached from ``(lat, lon)`` ``[B]`` by (east, north) km moves ``[B, 2]``."""
    return from_local_km(lat_deg, lon_deg, move_en_km[:, 0], move_en_km[:, 1])


#: A state-aware actor: (the window's FeatureBatch, its lat, lon ``[B, S + 1]``) -> actions.
Actor = Callable[[FeatureBatch, FloatArray, FloatArray], npt.NDArray[np.floating]]


def rollout(
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    policy: Policy,
    config: FeatureConfig,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """Forecast ``steps`` hourly positions ``[B, steps]`` after windows ``[B, S + 1]``.

    The window slides by one hour per step: the oldest position drops out and the prediction joins,
    so step k sees k of its own predictions. One batched policy call per step.
    """
    return rollout_actor(
        lat_hist_deg, lon_hist_deg, lambda batch, _lat, _lon: policy(batch.maps), config, steps
    )


def rollout_actor(
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    actor: Actor,
    config: FeatureConfig,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rollout` for an actor that reads more than the rasters (the window's positions too,
    as the sequence baselines do); same sliding window, prior and action decoding."""
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64)).copy()
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64)).copy()
    out_lat = np.empty((lat.shape[0], steps))
    out_lon = np.empty((lat.shape[0], steps))
    for k in range(steps):
        batch = build_features(lat, lon, config)
        action = np.asarray(actor(batch, lat, lon), np.float64)
        move = decode_action(batch, action, config)
        nxt_lat, nxt_lon = step_positions(lat[:, -1], lon[:, -1], move)
        out_lat[:, k], out_lon[:, k] = nxt_lat, nxt_lon
        lat = np.concatenate([lat[:, 1:], nxt_lat[:, None]], axis=1)
        lon = np.concatenate([lon[:, 1:], nxt_lon[:, None]], axis=1)
    return out_lat, out_lon
