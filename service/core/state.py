"""The vessel's current state beside the rasters: its fine track and region-invariant state vector.

One representation is shared by training and the service (issue 8, item 1):

- the **fine track**: the vessel's last 10 h on a 5-minute grid anchored at its latest fix
  (121 positions, oldest first, linear interpolation of the fixes), which the online window store
  (one fix per 300 s slot) and the dataset's per-minute points both provide;
- the **state vector** computed from it (:func:`state_vector`), only quantities that mean the same
  in any waters: the current velocity in the vessel's motion frame, speeds, the turn (the last
  half hour's cross-track speed), 3 h and 10 h straightness, and the window's own back-test
  evidence (how constant velocity, dead reckoning, stay-put and the centroid would have done at
  1-3 h from earlier origins inside this vessel's window);
- the four **priors** the actor chooses among (:class:`StateBatch`): constant velocity (the last
  hour's displacement), dead reckoning from the current velocity, stay-put, and the centroid
  (go to the mean position of the last :data:`CENTROID_HOURS` hours and hold it: where a vessel
  that shuttles, loiters or works one reach is on average).

The primitives (current velocity, straightness, back-test errors) are those of
:mod:`service.core.priors`, which the prior-gate baseline uses too: the current velocity is the
reported SOG/COG at the origin where present and plausible, else the fixes' chord over the newest
15 minutes (three fine steps). Every column of the vector is scaled by a fixed constant
(:data:`STATE_COLUMNS`), so the sidecar can name its order and units and the graph needs no
statistics of the training data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from service.core.ais import MAX_HORIZON_H, MAX_SOG_KN, MAX_STEP_KM, STEP_S
from service.core.features import to_frame
from service.core.geodesy import (
    FloatArray,
    bearing_deg,
    destination,
    from_local_km,
    haversine_km,
    knots_to_km_per_h,
    to_local_km,
)
from service.core.model_card import StateColumn, StateInputSpec
from service.core.priors import LEAD_S, LOOKBACKS_H, STRAIGHTNESS_SLACK_KM
from service.core.resample import interp_track

#: Seconds between two points of the fine track.
FINE_STEP_S: Final = 300
#: Fine steps in one hour.
FINE_PER_HOUR: Final = STEP_S // FINE_STEP_S
#: Hours the fine track covers behind the origin.
FINE_HOURS: Final = 10
#: Points of the fine track (10 h x 12 + the origin).
FINE_POINTS: Final = FINE_HOURS * FINE_PER_HOUR + 1
#: Origins (the origin and the whole hours before it) whose back-test errors are pooled.
BACKTEST_ORIGINS: Final = 4
#: A previous half-hour move shorter than this (km) carries no course to turn from.
MIN_TURN_MOVE_KM: Final = 0.3
#: Hours of fine track whose mean position is the centroid prior's target: where a vessel that
#: shuttles, loiters or works one reach is on average, when its next hours cannot be told from
#: its last (``benchmarks/bench_gate_variants.py``, variant ``centroid3``).
CENTROID_HOURS: Final = 3
#: Fine points the centroid averages (the origin's and ``CENTROID_HOURS`` before it).
CENTROID_POINTS: Final = CENTROID_HOURS * FINE_PER_HOUR + 1

#: The priors' short names in the back-test columns (order of :data:`PRIOR_NAMES`).
BACKTEST_METHODS: Final = ("cv", "dr", "sp", "ct")
#: (name, units, scale): column ``i`` of the vector is the quantity in ``units`` divided by scale.
STATE_COLUMNS: Final[tuple[tuple[str, str, float], ...]] = (
    ("velocity_right", "km/h", MAX_STEP_KM),
    ("velocity_forward", "km/h", MAX_STEP_KM),
    ("speed", "km/h", MAX_STEP_KM),
    ("cv_speed", "km/h", MAX_STEP_KM),
    ("velocity_cv_gap", "km/h", MAX_STEP_KM),
    ("turn_right", "km/h", MAX_STEP_KM),
    ("straightness_3h", "1", 1.0),
    ("straightness_10h", "1", 1.0),
    *(
        (f"backtest_{method}_{h}h", "log1p(km)", 3.0)
        for method in BACKTEST_METHODS
        for h in LOOKBACKS_H
    ),
)
STATE_NAMES: Final = tuple(c[0] for c in STATE_COLUMNS)
#: Columns of the one-hot forecast step appended per rollout step (:func:`with_step`).
STEP_NAMES: Final = tuple(f"step_{k}" for k in range(1, MAX_HORIZON_H + 1))
#: Every column of the actor's ``state`` input, in order.
INPUT_NAMES: Final = STATE_NAMES + STEP_NAMES
#: Columns whose sign flips when a track is mirrored across its forward axis.
RIGHT_HANDED: Final = ("velocity_right", "turn_right")
#: Order of the priors in the actor's ``priors_km`` input.
PRIOR_NAMES: Final = ("constant_velocity", "dead_reckoning", "stay_put", "centroid")


@dataclass(frozen=True)
class StateBatch:
    """State vectors and priors of a batch of vessels at their origins."""

    values: npt.NDArray[np.float32]
    """``[B, len(STATE_NAMES)]`` scaled state vector (see :data:`STATE_COLUMNS`)."""
    cv_move_en_km: FloatArray
    """``[B, 2]`` (east, north) km of the last hour's displacement (the constant-velocity prior)."""
    dr_move_en_km: FloatArray
    """``[B, 2]`` (east, north) km the current velocity covers in one hour (dead reckoning)."""
    from_sog: npt.NDArray[np.bool_]
    """``[B]`` True where the velocity is the reported SOG/COG, False where it is the fixes'."""
    centroid_en_km: FloatArray
    """``[B, 2]`` (east, north) km from the origin of the mean position of the last
    :data:`CENTROID_HOURS` of the fine track (the centroid prior's target)."""

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def priors_en_km(self, offset_en_km: FloatArray | None = None) -> FloatArray:
        """``[B, 4, 2]`` (east, north) km of the hourly move of each prior (:data:`PRIOR_NAMES`)
        from where the rolled vessel stands, ``offset_en_km`` ``[B, 2]`` from the origin (None:
        at the origin): constant velocity and dead reckoning repeat the origin's move, stay-put
        does not move, the centroid prior goes to (and then holds) the origin's centroid."""
        zero = np.zeros_like(self.cv_move_en_km)
        to_centroid = self.centroid_en_km if offset_en_km is None else (
            self.centroid_en_km - offset_en_km
        )  # fmt: skip
        return np.stack([self.cv_move_en_km, self.dr_move_en_km, zero, to_centroid], axis=1)

    def subset(self, index: npt.NDArray[np.bool_] | npt.NDArray[np.int64]) -> StateBatch:
        """The rows selected by a mask or index array."""
        return StateBatch(
            self.values[index], self.cv_move_en_km[index], self.dr_move_en_km[index],
            self.from_sog[index], self.centroid_en_km[index],
        )  # fmt: skip

    @staticmethod
    def concat(parts: list[StateBatch]) -> StateBatch:
        """The rows of ``parts`` in order."""
        return StateBatch(
            np.concatenate([p.values for p in parts]),
            np.concatenate([p.cv_move_en_km for p in parts]),
            np.concatenate([p.dr_move_en_km for p in parts]),
            np.concatenate([p.from_sog for p in parts]),
            np.concatenate([p.centroid_en_km for p in parts]),
        )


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


#: The pooled back-test as rows: one per (origin j, lookback L), origin-major. Each row reads
#: the fine track at these distances back from its last point: the prior's start (j + L hours
#: back), the hour before the start, the lead 15 minutes before the start, and the origin (j
#: hours back) the prior is scored at.
_BT_BACK: Final = np.tile(np.array(LOOKBACKS_H), BACKTEST_ORIGINS)
_BT_ORIGIN: Final = np.repeat(np.arange(BACKTEST_ORIGINS), len(LOOKBACKS_H))
_BT_START: Final = FINE_PER_HOUR * (_BT_ORIGIN + _BT_BACK)
_BT_PREV: Final = _BT_START + FINE_PER_HOUR
_BT_LEAD: Final = _BT_START + LEAD_S // FINE_STEP_S
_BT_END: Final = FINE_PER_HOUR * _BT_ORIGIN
_BT_ROWS: Final = len(_BT_BACK)
#: Half an hour of fine steps (the turn's moves).
_HALF: Final = FINE_PER_HOUR // 2


@dataclass(frozen=True)
class _Evidence:
    """What the state vector reads of a fine track, from a few stacked numpy calls."""

    backtest_km: FloatArray
    """``[B, 4, len(LOOKBACKS_H)]`` pooled back-test errors (:func:`window_backtest_km`)."""
    centroid_en_km: FloatArray
    """``[B, 2]`` the origin's centroid (:attr:`StateBatch.centroid_en_km`)."""
    fix_kn: FloatArray
    """``[B]`` the fixes' speed over the last 15 minutes (priors.fix_velocity)."""
    fix_course_deg: FloatArray
    cv_move_en_km: FloatArray
    """``[B, 2]`` the last hour's move (displacements_km of the last two hourly points)."""
    turn_xy_km: FloatArray
    """``[B, 3, 2]`` (east, north) of the points 1 h, 30 min and 0 min back, origin frame."""
    path_km: FloatArray
    """``[B, FINE_HOURS]`` haversine length of each hourly move, oldest first."""
    chord_3h_km: FloatArray
    chord_10h_km: FloatArray


def _evidence(lat: FloatArray, lon: FloatArray, *, full: bool) -> _Evidence:
    """The back-test of :func:`service.core.priors.backtest_errors_km` on each origin's window,
    the fixes' velocity (:func:`service.core.priors.fix_velocity`), and (``full``) the moves and
    distances the rest of the state vector needs, element for element as those functions
    compute them, but as one row each of a few stacked calls (one haversine, one bearing, one
    to_local_km...) instead of a loop of small ones: a lone vessel's state vector costs
    per-call overhead, not arithmetic."""
    b, points = lat.shape
    last = points - 1
    start, prev, lead, end = (last - i for i in (_BT_START, _BT_PREV, _BT_LEAD, _BT_END))
    hourly = np.arange(last - FINE_PER_HOUR * FINE_HOURS, last + 1, FINE_PER_HOUR)
    # The fixes' velocity of the origin (column 0) and of each row's start.
    v_at = np.concatenate([[last], start])
    v_from = np.concatenate([[last - LEAD_S // FINE_STEP_S], lead])
    p_lat, p_lon, l_lat, l_lon = lat[:, v_at], lon[:, v_at], lat[:, v_from], lon[:, v_from]
    dist = haversine_km(l_lat, l_lon, p_lat, p_lon)
    speed_kn = dist / (LEAD_S / 3600.0) / knots_to_km_per_h(1.0)
    course = bearing_deg(l_lat, l_lon, p_lat, p_lon)
    s_lat, s_lon = p_lat[:, 1:], p_lon[:, 1:]
    # Local moves: each row's last hour before its start; the origin's last hour; the turn
    # rate's points relative to the origin.
    if full:
        m_from = np.concatenate([prev, [hourly[-2]], [last] * 3])
        m_to = np.concatenate([start, [last], [last - 2 * _HALF, last - _HALF, last]])
    else:
        m_from, m_to = prev, start
    east, north = to_local_km(lat[:, m_from], lon[:, m_from], lat[:, m_to], lon[:, m_to])
    move_e, move_n = east[:, :_BT_ROWS], north[:, :_BT_ROWS]
    # Constant velocity: that move re-applied L times (service.core.kinematics).
    cv_lat, cv_lon = from_local_km(s_lat, s_lon, move_e, move_n)
    for k in range(2, max(LOOKBACKS_H) + 1):
        more = np.flatnonzero(k <= _BT_BACK)
        c_lat, c_lon = from_local_km(
            cv_lat[:, more], cv_lon[:, more], move_e[:, more], move_n[:, more]
        )
        cv_lat[:, more], cv_lon[:, more] = c_lat, c_lon
    # Dead reckoning at the fixes' velocity for L hours (service.core.priors.dead_reckon).
    km = knots_to_km_per_h(speed_kn[:, 1:]) * _BT_BACK.astype(np.float64)
    dr_lat, dr_lon = destination(s_lat, s_lon, course[:, 1:], km)
    # The centroid of the CENTROID_HOURS before each row's start (and before the origin, the
    # last row), in the frame tangent at that start; the back-test holds it from there.
    anchor = np.concatenate([start, [last]])
    c_idx = anchor[:, None] - np.arange(CENTROID_POINTS - 1, -1, -1)[None, :]
    c_east, c_north = to_local_km(
        lat[:, anchor, None], lon[:, anchor, None], lat[:, c_idx], lon[:, c_idx]
    )
    c_east, c_north = c_east.mean(axis=2), c_north.mean(axis=2)
    ct_lat, ct_lon = from_local_km(s_lat, s_lon, c_east[:, :-1], c_north[:, :-1])
    # Where each prior ended against the origin it is scored at (stay-put: the start itself),
    # then the hourly moves and the two chords of the straightness.
    e_lat, e_lon = lat[:, end], lon[:, end]
    n_pri = len(BACKTEST_METHODS)
    lat1 = [np.stack([cv_lat, dr_lat, s_lat, ct_lat], axis=-1).reshape(b, -1)]
    lon1 = [np.stack([cv_lon, dr_lon, s_lon, ct_lon], axis=-1).reshape(b, -1)]
    lat2 = [np.repeat(e_lat, n_pri, axis=1)]
    lon2 = [np.repeat(e_lon, n_pri, axis=1)]
    if full:
        h_from = np.concatenate([hourly[:-1], [hourly[-4], hourly[0]]])
        h_to = np.concatenate([hourly[1:], [last, last]])
        lat1.append(lat[:, h_from])
        lon1.append(lon[:, h_from])
        lat2.append(lat[:, h_to])
        lon2.append(lon[:, h_to])
    miss = haversine_km(
        np.concatenate(lat1, axis=1),
        np.concatenate(lon1, axis=1),
        np.concatenate(lat2, axis=1),
        np.concatenate(lon2, axis=1),
    )
    n_err = n_pri * _BT_ROWS
    # [B, origin, lookback, prior] -> [origin, B, prior, lookback]: the layout (and so the
    # order of additions) of the pooled back-test's mean over origins.
    err = miss[:, :n_err].reshape(b, BACKTEST_ORIGINS, len(LOOKBACKS_H), n_pri)
    err = err.transpose(1, 0, 3, 2)
    sq = np.ascontiguousarray(err) ** 2
    backtest = np.asarray(np.sqrt(sq.mean(axis=0)), np.float64)
    empty = np.empty((b, 0))
    return _Evidence(
        backtest_km=backtest,
        centroid_en_km=np.stack([c_east[:, -1], c_north[:, -1]], axis=-1),
        fix_kn=speed_kn[:, 0],
        fix_course_deg=course[:, 0],
        cv_move_en_km=np.stack([east[:, _BT_ROWS], north[:, _BT_ROWS]], axis=-1) if full else empty,
        turn_xy_km=np.stack([east[:, _BT_ROWS + 1 :], north[:, _BT_ROWS + 1 :]], axis=-1)
        if full
        else empty,
        path_km=np.ascontiguousarray(miss[:, n_err : n_err + FINE_HOURS]) if full else empty,
        chord_3h_km=miss[:, -2] if full else empty,
        chord_10h_km=miss[:, -1] if full else empty,
    )


def window_backtest_km(fine_lat_deg: FloatArray, fine_lon_deg: FloatArray) -> FloatArray:
    """``[B, 4, len(LOOKBACKS_H)]`` RMS over ``BACKTEST_ORIGINS`` origins (the origin and the
    whole hours before it) of :func:`service.core.priors.backtest_errors_km`: how far each prior,
    started 1, 2 and 3 h earlier, ended from where the vessel was; several origins make the
    evidence steadier than one. Every (origin, lookback) pair is one row of stacked calls
    (:func:`_evidence`); ``tests/service/test_forecast_path_equivalence.py`` pins the values to
    ``backtest_errors_km`` on each origin's window."""
    lat = np.atleast_2d(np.asarray(fine_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(fine_lon_deg, np.float64))
    return _evidence(lat, lon, full=False).backtest_km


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

    The quantities are :mod:`service.core.priors`' (current velocity, straightness, back-test
    errors), computed in a few stacked calls (:func:`_evidence`); the values are those of the
    plain composition of those functions (a test pins them).
    """
    lat = np.atleast_2d(np.asarray(fine_lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(fine_lon_deg, np.float64))
    assert lat.shape == lon.shape and lat.shape[1] == FINE_POINTS, (
        f"fine tracks must hold {FINE_POINTS} points, got {lat.shape}"
    )
    b = lat.shape[0]
    heading = np.asarray(heading_en, np.float64).reshape(b, 2)
    ev = _evidence(lat, lon, full=True)

    # Current velocity (service.core.priors.current_velocity): the reported SOG/COG where both
    # are finite and the speed is at most 30 kn, else the fixes' velocity over 15 minutes.
    sog = np.broadcast_to(np.asarray(sog_kn, np.float64), (b,))
    cog = np.broadcast_to(np.asarray(cog_deg, np.float64), (b,))
    ok = np.isfinite(sog) & np.isfinite(cog) & (sog >= 0) & (sog <= MAX_SOG_KN)
    speed_kn = np.where(ok, sog, ev.fix_kn)
    course_deg = np.where(ok, cog, ev.fix_course_deg)
    from_sog = (speed_kn != ev.fix_kn) | (course_deg != ev.fix_course_deg)
    speed = knots_to_km_per_h(speed_kn)
    course = np.radians(course_deg)
    velocity = np.stack([speed * np.sin(course), speed * np.cos(course)], axis=-1)

    cv_move = ev.cv_move_en_km
    v_rf = to_frame(velocity, heading)
    cv_speed = np.linalg.norm(cv_move, axis=-1)
    gap = np.linalg.norm(velocity - cv_move, axis=-1)

    # Turn: the last half hour's velocity across the course of the half hour before it, to
    # starboard > 0 (km/h). A cross-track speed rather than an angle rate: an angle between two
    # short moves of a slow or drifting vessel is noise (a quarter of the tracktable windows
    # gave over 180 deg/h), while this is bounded by how fast the vessel goes and is smooth
    # through a reversal. Zero where the earlier move is too short to have a course.
    xy = ev.turn_xy_km
    a = xy[:, 1] - xy[:, 0]
    c = xy[:, 2] - xy[:, 1]
    cross = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
    a_len = np.linalg.norm(a, axis=-1)
    turn_right = np.where(
        a_len >= MIN_TURN_MOVE_KM, -cross / np.maximum(a_len, MIN_TURN_MOVE_KM) / 0.5, 0.0
    )

    # Straightness (service.core.priors.straightness): chord over path of 3 h and 10 h.
    s3 = ev.chord_3h_km / (ev.path_km[:, -3:].sum(axis=1) + STRAIGHTNESS_SLACK_KM)
    s10 = ev.chord_10h_km / (ev.path_km.sum(axis=1) + STRAIGHTNESS_SLACK_KM)
    bt = np.log1p(ev.backtest_km).reshape(b, -1)

    raw = np.concatenate(
        [
            v_rf,
            speed[:, None],
            cv_speed[:, None],
            gap[:, None],
            turn_right[:, None],
            s3[:, None],
            s10[:, None],
            bt,
        ],
        axis=1,
    )
    values = (raw / _SCALE).astype(np.float32)
    return StateBatch(
        values=values, cv_move_en_km=cv_move, dr_move_en_km=velocity, from_sog=from_sog,
        centroid_en_km=ev.centroid_en_km,
    )  # fmt: skip


#: Each column's scale (:data:`STATE_COLUMNS`).
_SCALE: Final = np.array([c[2] for c in STATE_COLUMNS])


def with_step(values: npt.NDArray[np.float32], step: int) -> npt.NDArray[np.float32]:
    """``[B, len(INPUT_NAMES)]``: state vectors and the one-hot of (0-based) forecast ``step``."""
    assert 0 <= step < MAX_HORIZON_H, f"step must be in 0..{MAX_HORIZON_H - 1}, got {step}"
    onehot = np.zeros((values.shape[0], MAX_HORIZON_H), np.float32)
    onehot[:, step] = 1.0
    return np.concatenate([values.astype(np.float32), onehot], axis=1)


def priors_in_frame(
    state: StateBatch, heading_en: npt.ArrayLike, offset_en_km: FloatArray | None = None
) -> npt.NDArray[np.float32]:
    """``[B, 4, 2]`` (right, forward) km of the priors' moves (:meth:`StateBatch.priors_en_km`,
    from ``offset_en_km``) in the frames ``heading_en`` [B, 2]."""
    return to_frame(state.priors_en_km(offset_en_km), heading_en).astype(np.float32)


def input_spec(state_name: str = "state", priors_name: str = "priors_km") -> StateInputSpec:
    """The sidecar's description of the state and priors inputs (names, order, units)."""
    columns = [StateColumn(name=n, units=u, scale=s) for n, u, s in STATE_COLUMNS]
    columns += [StateColumn(name=n, units="1", scale=1.0) for n in STEP_NAMES]
    return StateInputSpec(
        state_name=state_name,
        columns=columns,
        priors_name=priors_name,
        priors=list(PRIOR_NAMES),
        fine_step_s=FINE_STEP_S,
        fine_points=FINE_POINTS,
    )
