"""A frozen copy of the forecast path as it was before the performance work of issue 9
(commit 327bc57): rasters, state vector, fine track and rollout, written the plain way.

tests/service/test_forecast_path_equivalence.py checks that the service's (faster) path gives the
same forecasts, state vectors and rasters as this reference on real tracks. Only the elementwise
primitives (service.core.geodesy, service.core.priors, service.core.resample) are shared; edit
nothing here except to follow a deliberate change of the numerics.
"""

# ruff: noqa
# mypy: ignore-errors

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from service.core.ais import MAX_HORIZON_H
from service.core.features import FeatureBatch, FeatureConfig
from service.core.geodesy import (
    FloatArray,
    from_local_km,
    haversine_km,
    knots_to_km_per_h,
    to_local_km,
)
from service.core.priors import (
    LEAD_S,
    LOOKBACKS_H,
    backtest_errors_km,
    current_velocity,
    fix_velocity,
    straightness,
)
from service.core.resample import interp_track
from service.core.state import (
    BACKTEST_ORIGINS,
    CENTROID_POINTS,
    FINE_HOURS,
    FINE_PER_HOUR,
    FINE_POINTS,
    FINE_STEP_S,
    MIN_TURN_MOVE_KM,
    STATE_COLUMNS,
    StateBatch,
)


def displacements_km(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike) -> FloatArray:
    """``[..., S, 2]`` (east, north) km of each hourly move of ``[..., S + 1]`` positions.

    Each move is measured in the frame tangent at its starting point (the raster's centre).
    """
    lat = np.asarray(lat_deg, np.float64)
    lon = np.asarray(lon_deg, np.float64)
    east, north = to_local_km(lat[..., :-1], lon[..., :-1], lat[..., 1:], lon[..., 1:])
    return np.stack([east, north], axis=-1)


def to_frame(vec_en: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """(east, north) vectors ``[B, ..., 2]`` into (right, forward) for headings ``[B, 2]``."""
    v = np.asarray(vec_en, np.float64)
    h = np.asarray(heading, np.float64).reshape((-1,) + (1,) * (v.ndim - 2) + (2,))
    he, hn = h[..., 0], h[..., 1]
    e, n = v[..., 0], v[..., 1]
    return np.stack([e * hn - n * he, e * he + n * hn], axis=-1)


def from_frame(vec_rf: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`to_frame`: (right, forward) back to (east, north)."""
    v = np.asarray(vec_rf, np.float64)
    h = np.asarray(heading, np.float64).reshape((-1,) + (1,) * (v.ndim - 2) + (2,))
    he, hn = h[..., 0], h[..., 1]
    x, y = v[..., 0], v[..., 1]
    return np.stack([x * hn + y * he, -x * he + y * hn], axis=-1)


def motion_heading(disp_en: FloatArray, config: FeatureConfig) -> FloatArray:
    """``[B, 2]`` unit forward vectors: the direction of the latest motion, north when stopped."""
    batch = disp_en.shape[0]
    if config.frame == "north":
        return np.tile(np.array([0.0, 1.0]), (batch, 1))
    recent = disp_en[:, -config.heading_steps :, :].sum(axis=1)
    norm = np.linalg.norm(recent, axis=-1, keepdims=True)
    moving = norm[:, 0] >= config.min_heading_km
    heading = np.tile(np.array([0.0, 1.0]), (batch, 1))
    heading[moving] = recent[moving] / norm[moving]
    return heading


def rasterise(disp_rf: npt.ArrayLike, config: FeatureConfig) -> npt.NDArray[np.float32]:
    """``[B, S, N, N]`` maps of ``[B, S, 2]`` (right, forward) displacements in km."""
    d = np.asarray(disp_rf, np.float64)
    batch, steps, _ = d.shape
    n = config.grid_n
    maps = np.zeros((batch, steps, n, n), dtype=np.float32)
    b_idx, s_idx = np.meshgrid(np.arange(batch), np.arange(steps), indexing="ij")
    # Continuous cell coordinates: cell i covers [i, i + 1) * cell_km - span_km.
    pos = (d + config.span_km) / config.cell_km
    if config.encoding == "onehot":
        idx = np.clip(np.floor(pos), 0, n - 1).astype(np.int64)
        maps[b_idx, s_idx, idx[..., 1], idx[..., 0]] = 1.0
        return maps
    # Bilinear: centres sit at i + 0.5; clip onto the outermost centres, never drop.
    centre = np.clip(pos - 0.5, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(centre), n - 2).astype(np.int64)
    frac = (centre - i0).astype(np.float32)
    fx, fy = frac[..., 0], frac[..., 1]
    ix, iy = i0[..., 0], i0[..., 1]
    maps[b_idx, s_idx, iy, ix] = (1 - fx) * (1 - fy)
    maps[b_idx, s_idx, iy, ix + 1] = fx * (1 - fy)
    maps[b_idx, s_idx, iy + 1, ix] = (1 - fx) * fy
    maps[b_idx, s_idx, iy + 1, ix + 1] = fx * fy
    return maps


def build_features(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, config: FeatureConfig
) -> FeatureBatch:
    """States for windows of ``history_steps + 1`` hourly positions ``[B, S + 1]``, oldest first."""
    lat = np.atleast_2d(np.asarray(lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_deg, np.float64))
    expected = config.history_steps + 1
    assert lat.shape == lon.shape and lat.shape[-1] == expected, (
        f"windows must hold {expected} hourly positions, got lat {lat.shape}, lon {lon.shape}"
    )
    disp_en = displacements_km(lat, lon)
    return features_from_displacements(disp_en, config)


def features_from_displacements(disp_en: npt.ArrayLike, config: FeatureConfig) -> FeatureBatch:
    """States from ``[B, S, 2]`` (east, north) hourly displacements in km (see build_features)."""
    d = np.asarray(disp_en, np.float64)
    heading = motion_heading(d, config)
    disp_rf = to_frame(d, heading)
    maps = rasterise(disp_rf, config)
    if config.prior == "constant_velocity":
        prior = disp_rf[:, -1, :].copy()
    else:
        prior = np.zeros((d.shape[0], 2))
    return FeatureBatch(maps=maps, heading=heading, prior_km=prior)


def clip_norm_km(vec: npt.ArrayLike, max_km: float) -> FloatArray:
    """Vectors ``[..., 2]`` scaled down (never dropped) to at most ``max_km`` long."""
    v = np.asarray(vec, np.float64)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    scale = np.minimum(1.0, max_km / np.maximum(norm, 1e-12))
    return np.asarray(v * scale, np.float64)


def decode_action(
    batch: FeatureBatch, action_km: npt.ArrayLike, config: FeatureConfig
) -> FloatArray:
    """``[B, 2]`` (east, north) km of the next hourly move for actions in the windows' frames."""
    move_rf = clip_norm_km(batch.prior_km + np.asarray(action_km, np.float64), config.max_step_km)
    return from_frame(move_rf, batch.heading)


def fine_times_s(t_origin_s: float) -> FloatArray:
    """``[FINE_POINTS]`` epoch seconds of the fine grid ending at ``t_origin_s``, oldest first."""
    steps = np.arange(FINE_POINTS - 1, -1, -1, dtype=np.float64)
    return float(t_origin_s) - FINE_STEP_S * steps


def fine_track(
    t_s: npt.ArrayLike, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """``[FINE_POINTS]`` positions of a sorted track on the 5-minute grid ending at its last fix.

    Linear interpolation (:func:`service.core.resample.interp_track`); grid times before the first
    fix take the first fix (the caller checks the track covers 10 h, as the model needs).
    """
    t = np.asarray(t_s, np.float64)
    return interp_track(t, lat_deg, lon_deg, fine_times_s(float(t[-1])))


def lead_positions(
    fine_lat_deg: FloatArray, fine_lon_deg: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``[B, LEADS]`` the fine track at :func:`service.core.priors.lead_times_s` of its origin
    (origin - L h - 15 min, L = 0..3): grid points, since 15 min is three fine steps."""
    last = fine_lat_deg.shape[1] - 1
    idx = [last - FINE_PER_HOUR * h - LEAD_S // FINE_STEP_S for h in (0, *LOOKBACKS_H)]
    return fine_lat_deg[:, idx], fine_lon_deg[:, idx]


def window_backtest_km(fine_lat_deg: FloatArray, fine_lon_deg: FloatArray) -> FloatArray:
    """``[B, 3, len(LOOKBACKS_H)]`` RMS over ``BACKTEST_ORIGINS`` origins (the origin and the
    whole hours before it) of :func:`service.core.priors.backtest_errors_km`: how far each prior,
    started 1, 2 and 3 h earlier, ended from where the vessel was; several origins make the
    evidence steadier than one. One call over the stacked origins (each a window of equal length
    ending at that origin)."""
    b, points = fine_lat_deg.shape
    span = points - FINE_PER_HOUR * (BACKTEST_ORIGINS - 1)
    ends = [points - FINE_PER_HOUR * j for j in range(BACKTEST_ORIGINS)]
    lat = np.concatenate([fine_lat_deg[:, e - span : e] for e in ends])
    lon = np.concatenate([fine_lon_deg[:, e - span : e] for e in ends])
    lead_lat, lead_lon = lead_positions(lat, lon)
    hourly = slice(None, None, FINE_PER_HOUR)
    err = backtest_errors_km(lat[:, hourly], lon[:, hourly], lead_lat, lead_lon)
    # The centroid prior (added with it): the centroid of the CENTROID_POINTS fine points up to
    # L hours before the origin, held from there.
    ct = []
    for back in LOOKBACKS_H:
        start = span - 1 - FINE_PER_HOUR * back
        pts = slice(start - CENTROID_POINTS + 1, start + 1)
        e, n = to_local_km(
            lat[:, start : start + 1], lon[:, start : start + 1], lat[:, pts], lon[:, pts]
        )
        c_lat, c_lon = from_local_km(lat[:, start], lon[:, start], e.mean(axis=1), n.mean(axis=1))
        ct.append(haversine_km(c_lat, c_lon, lat[:, -1], lon[:, -1]))
    err = np.concatenate([err, np.stack(ct, axis=1)[:, None, :]], axis=1)
    sq = (err**2).reshape(BACKTEST_ORIGINS, b, *err.shape[1:])
    return np.asarray(np.sqrt(sq.mean(axis=0)), np.float64)


def state_vector(
    fine_lat_deg: npt.ArrayLike,
    fine_lon_deg: npt.ArrayLike,
    sog_kn: npt.ArrayLike,
    cog_deg: npt.ArrayLike,
    heading_en: npt.ArrayLike,
) -> StateBatch:
    """State vectors and priors from fine tracks ``[B, FINE_POINTS]`` (oldest first).

    Args:
        fine_lat_deg, fine_lon_deg: the fine tracks (:func:`fine_track`).
        sog_kn, cog_deg: ``[B]`` the reported SOG/COG at the origin (NaN where absent).
        heading_en: ``[B, 2]`` unit (east, north) forward axis of each vessel's motion frame (the
            ``heading`` of :func:`service.core.features.build_features` of its hourly window).
    """
    lat = np.atleast_2d(np.asarray(fine_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(fine_lon_deg, np.float64))
    assert lat.shape == lon.shape and lat.shape[1] == FINE_POINTS, (
        f"fine tracks must hold {FINE_POINTS} points, got {lat.shape}"
    )
    b = lat.shape[0]
    heading = np.asarray(heading_en, np.float64).reshape(b, 2)
    hourly = slice(None, None, FINE_PER_HOUR)
    hist_lat, hist_lon = lat[:, hourly], lon[:, hourly]
    lead_lat, lead_lon = lead_positions(lat, lon)

    sog = np.broadcast_to(np.asarray(sog_kn, np.float64), (b,))
    cog = np.broadcast_to(np.asarray(cog_deg, np.float64), (b,))
    speed_kn, course_deg = current_velocity(
        lat[:, -1], lon[:, -1], lead_lat[:, 0], lead_lon[:, 0], sog, cog
    )
    fix_kn, fix_course = fix_velocity(lat[:, -1], lon[:, -1], lead_lat[:, 0], lead_lon[:, 0])
    from_sog = (speed_kn != fix_kn) | (course_deg != fix_course)
    speed = knots_to_km_per_h(speed_kn)
    course = np.radians(course_deg)
    velocity = np.stack([speed * np.sin(course), speed * np.cos(course)], axis=-1)

    cv_move = displacements_km(hist_lat[:, -2:], hist_lon[:, -2:])[:, -1]
    v_rf = to_frame(velocity, heading)
    cv_speed = np.linalg.norm(cv_move, axis=-1)
    gap = np.linalg.norm(velocity - cv_move, axis=-1)

    # Turn: the last half hour's velocity across the previous half hour's course, to starboard.
    east, north = to_local_km(lat[:, -1:], lon[:, -1:], lat, lon)
    xy = np.stack([east, north], axis=-1)
    half = FINE_PER_HOUR // 2
    a = xy[:, -1 - half] - xy[:, -1 - 2 * half]
    c = xy[:, -1] - xy[:, -1 - half]
    cross = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
    a_len = np.linalg.norm(a, axis=-1)
    turn_right = np.where(
        a_len >= MIN_TURN_MOVE_KM, -cross / np.maximum(a_len, MIN_TURN_MOVE_KM) / 0.5, 0.0
    )

    s3 = straightness(hist_lat, hist_lon, 3)
    s10 = straightness(hist_lat, hist_lon, FINE_HOURS)
    bt = np.log1p(window_backtest_km(lat, lon)).reshape(b, -1)

    raw = np.concatenate(
        [
            v_rf,
            speed[:, None],
            cv_speed[:, None],
            gap[:, None],
            np.clip(turn_right, -360.0, 360.0)[:, None],
            s3[:, None],
            s10[:, None],
            bt,
        ],
        axis=1,
    )
    scale = np.array([c[2] for c in STATE_COLUMNS])
    values = (raw / scale).astype(np.float32)
    c_e, c_n = to_local_km(
        lat[:, -1:], lon[:, -1:], lat[:, -CENTROID_POINTS:], lon[:, -CENTROID_POINTS:]
    )
    centroid = np.stack([c_e.mean(axis=1), c_n.mean(axis=1)], axis=-1)
    return StateBatch(
        values=values,
        cv_move_en_km=cv_move,
        dr_move_en_km=velocity,
        from_sog=from_sog,
        centroid_en_km=centroid,
    )


def with_step(values: npt.NDArray[np.float32], step: int) -> npt.NDArray[np.float32]:
    onehot = np.zeros((values.shape[0], MAX_HORIZON_H), np.float32)
    onehot[:, step] = 1.0
    return np.concatenate([values.astype(np.float32), onehot], axis=1)


def priors_in_frame(
    state: StateBatch, heading_en: npt.ArrayLike, offset_en=None
) -> npt.NDArray[np.float32]:
    """``[B, 4, 2]`` (right, forward) km of the priors in the frames ``heading_en`` [B, 2]."""
    return to_frame(state.priors_en_km(offset_en), heading_en).astype(np.float32)


def step_positions(
    lat_deg: FloatArray, lon_deg: FloatArray, move_en_km: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Positions reached from ``(lat, lon)`` ``[B]`` by (east, north) km moves ``[B, 2]``."""
    return from_local_km(lat_deg, lon_deg, move_en_km[:, 0], move_en_km[:, 1])


#: A state-aware actor: (the window's FeatureBatch, its lat, lon ``[B, S + 1]``) -> actions.
Actor = Callable[[FeatureBatch, FloatArray, FloatArray], npt.NDArray[np.floating]]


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


#: A state-input policy: (rasters ``[B, C, N, N]``, state ``[B, D]``, priors ``[B, 3, 2]`` km in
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
) -> tuple[FloatArray, FloatArray]:
    """:func:`rollout` for an actor with the state vector and the priors as inputs.

    The window slides as in :func:`rollout` (each prediction fed back into the rasters); the
    state vector is the origin's evidence throughout, with the step index appended
    (:func:`service.core.state.with_step`), and the three priors (constant velocity, dead
    reckoning, stay-put, fixed at the origin in east/north) are re-expressed in each rolled
    window's frame. ``map_patches`` (a model retrained with ``--traffic-map``): the traffic-map
    channels at each rolled step's origin and heading, appended to the rasters (None: none).
    """

    step = 0
    o_lat = np.atleast_2d(np.asarray(lat_hist_deg, np.float64))[:, -1]
    o_lon = np.atleast_2d(np.asarray(lon_hist_deg, np.float64))[:, -1]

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
        e, n = to_local_km(o_lat, o_lon, _lat[:, -1], _lon[:, -1])
        return policy(maps, state_k, priors_in_frame(state, batch.heading, np.stack([e, n], -1)))

    return rollout_actor(lat_hist_deg, lon_hist_deg, actor, config, steps)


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
    heading = build_features(lat_hist_deg, lon_hist_deg, config).heading
    state = state_vector(
        np.asarray(fine_lat_deg, np.float64),
        np.asarray(fine_lon_deg, np.float64),
        np.asarray(sog_kn, np.float64),
        np.asarray(cog_deg, np.float64),
        heading,
    )
    return rollout_state(lat_hist_deg, lon_hist_deg, state, policy, config, steps, map_patches)
