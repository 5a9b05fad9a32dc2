"""Autoregressive multi-hour forecasts: each predicted hourly position is fed back into the window.

The same loop serves the online forecasts (ONNX Runtime policy) and the offline evaluation
(PyTorch or ONNX policy), so a forecast from ``vts evaluate`` and one from the API agree for the
same history.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from service.core.features import (
    FeatureBatch,
    FeatureConfig,
    RasterBuffer,
    build_features,
    decode_action,
    displacements_km,
    features_from_displacements,
    to_frame,
)
from service.core.geodesy import FloatArray, from_local_km, to_local_km
from service.core.priors import local_km
from service.core.state import StateBatch, state_vector, with_step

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
    first: FeatureBatch | None = None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rollout` for an actor that reads more than the rasters (the window's positions too,
    as the sequence baselines do); same sliding window, prior and action decoding.

    ``first``: the windows' own features (:func:`service.core.features.build_features`), when
    the caller has built them already. Each later step measures only the move that joined the
    window (the others are the previous window's, element for element the same numbers
    ``build_features`` would compute again), and writes its rasters into one buffer
    (:class:`service.core.features.RasterBuffer`): the maps an actor is handed are valid during
    its call only (copy them to keep them).
    """
    lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64)).copy()
    lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64)).copy()
    expected = config.history_steps + 1
    assert lat.shape == lon.shape and lat.shape[-1] == expected, (
        f"windows must hold {expected} hourly positions, got lat {lat.shape}, lon {lon.shape}"
    )
    out_lat = np.empty((lat.shape[0], steps))
    out_lon = np.empty((lat.shape[0], steps))
    disp = displacements_km(lat, lon)
    rasters = RasterBuffer()
    batch = first if first is not None else features_from_displacements(disp, config, rasters)
    for k in range(steps):
        action = np.asarray(actor(batch, lat, lon), np.float64)
        move = decode_action(batch, action, config)
        nxt_lat, nxt_lon = step_positions(lat[:, -1], lon[:, -1], move)
        out_lat[:, k], out_lon[:, k] = nxt_lat, nxt_lon
        if k + 1 == steps:
            break
        east, north = to_local_km(lat[:, -1], lon[:, -1], nxt_lat, nxt_lon)
        disp = np.concatenate([disp[:, 1:], np.stack([east, north], axis=-1)[:, None]], axis=1)
        lat = np.concatenate([lat[:, 1:], nxt_lat[:, None]], axis=1)
        lon = np.concatenate([lon[:, 1:], nxt_lon[:, None]], axis=1)
        batch = features_from_displacements(disp, config, rasters)
    return out_lat, out_lon


#: A state-input policy: (rasters ``[B, C, N, N]``, state ``[B, D]``, priors ``[B, 4, 2]`` km in
#: the window's frame) float32 -> deterministic actions ``[B, 2]`` (km, window frame).
StatePolicy = Callable[
    [npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]],
    npt.NDArray[np.floating],
]


#: Traffic-map patches ``[B, C, N, N]`` at positions ``[B]`` and headings ``[B, 2]`` (None: no
#: map), e.g. :meth:`service.predictor.OnnxPolicy.map_patches`.
MapPatches = Callable[[FloatArray, FloatArray, FloatArray], npt.NDArray[np.float32] | None]


def rollout_state(
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    state: StateBatch,
    policy: StatePolicy,
    config: FeatureConfig,
    steps: int,
    map_patches: MapPatches | None = None,
    first: FeatureBatch | None = None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rollout` for an actor with the state vector and the priors as inputs.

    The window slides as in :func:`rollout` (each prediction fed back into the rasters); the
    state vector is the origin's evidence throughout, with the step index appended
    (:func:`service.core.state.with_step`), and the priors' moves from where the rolled vessel
    stands (constant velocity and dead reckoning fixed at the origin in east/north, stay-put,
    and the move to the origin's centroid: :meth:`service.core.state.StateBatch.priors_en_km`)
    are expressed in each rolled window's frame. ``map_patches`` (a model retrained with
    ``--traffic-map``): the traffic-map channels at each rolled step's origin and heading,
    appended to the rasters (None: none).
    ``first``: the windows' features, if already built (:func:`rollout_actor`).
    """

    step = 0
    origin_lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))[:, -1]
    origin_lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))[:, -1]

    def actor(batch: FeatureBatch, _lat: FloatArray, _lon: FloatArray) -> npt.NDArray[np.floating]:
        nonlocal step
        state_k = with_step(state.values, step)
        step += 1
        maps = batch.maps
        extra = (
            None if map_patches is None else map_patches(_lat[:, -1], _lon[:, -1], batch.heading)
        )
        if extra is not None:
            maps = np.concatenate([maps, np.asarray(extra, np.float32)], axis=1)
        priors_en = state.priors_en_km(local_km(origin_lat, origin_lon, _lat[:, -1], _lon[:, -1]))
        priors = to_frame(priors_en, batch.heading).astype(np.float32)
        return policy(maps, state_k, priors)

    return rollout_actor(lat_hist_deg, lon_hist_deg, actor, config, steps, first)


def rollout_fine(
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    fine_lat_deg: npt.ArrayLike,
    fine_lon_deg: npt.ArrayLike,
    sog_kn: npt.ArrayLike,
    cog_deg: npt.ArrayLike,
    policy: StatePolicy,
    config: FeatureConfig,
    steps: int,
    map_patches: MapPatches | None = None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rollout_state` from each vessel's 5-minute fine track ``[B, FINE_POINTS]`` and its
    latest SOG/COG: the state vector is built as the service builds it
    (:func:`service.core.state.state_vector`, motion frame of the hourly history), so the online
    forecast and ``vts evaluate`` share one path."""
    first = build_features(lat_hist_deg, lon_hist_deg, config)
    state = state_vector(
        np.asarray(fine_lat_deg, np.float64),
        np.asarray(fine_lon_deg, np.float64),
        np.asarray(sog_kn, np.float64),
        np.asarray(cog_deg, np.float64),
        first.heading,
    )
    return rollout_state(
        lat_hist_deg, lon_hist_deg, state, policy, config, steps, map_patches, first
    )
