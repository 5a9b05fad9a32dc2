"""The vessel's current state beside the rasters: its fine track and region-invariant state vector.

One representation is shared by training and the service (issue 8, item 1):

- the **fine track**: the vessel's last 10 h on a 5-minute grid anchored at its latest fix
  (121 positions, oldest first, linear interpolation of the fixes), which the online window store
  (one fix per 300 s slot) and the dataset's per-minute points both provide;
- the **state vector** computed from it (:func:`state_vector`), only quantities that mean the same
  in any waters: the current velocity in the vessel's motion frame, speeds, turn rate, 3 h and 10 h
  straightness, and the window's own back-test evidence (how constant velocity, dead reckoning and
  stay-put would have done at 1-3 h from earlier origins inside this vessel's window);
- the three **priors** the actor chooses among (:class:`StateBatch`): constant velocity (the last
  hour's displacement), dead reckoning from the current velocity, stay-put.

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

from service.core.ais import MAX_HORIZON_H, MAX_STEP_KM, STEP_S
from service.core.features import displacements_km, to_frame
from service.core.geodesy import FloatArray, knots_to_km_per_h, to_local_km
from service.core.model_card import StateColumn, StateInputSpec
from service.core.priors import (
    LEAD_S,
    LOOKBACKS_H,
    backtest_errors_km,
    current_velocity,
    fix_velocity,
    straightness,
)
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
#: Moves shorter than this (km per 30 min) carry no direction for the turn rate.
MIN_TURN_MOVE_KM: Final = 0.3

#: (name, units, scale): column ``i`` of the vector is the quantity in ``units`` divided by scale.
STATE_COLUMNS: Final[tuple[tuple[str, str, float], ...]] = (
    ("velocity_right", "km/h", MAX_STEP_KM),
    ("velocity_forward", "km/h", MAX_STEP_KM),
    ("speed", "km/h", MAX_STEP_KM),
    ("cv_speed", "km/h", MAX_STEP_KM),
    ("velocity_cv_gap", "km/h", MAX_STEP_KM),
    ("turn_rate_right", "deg/h", 90.0),
    ("straightness_3h", "1", 1.0),
    ("straightness_10h", "1", 1.0),
    *(
        (f"backtest_{method}_{h}h", "log1p(km)", 3.0)
        for method in ("cv", "dr", "sp")
        for h in LOOKBACKS_H
    ),
)
STATE_NAMES: Final = tuple(c[0] for c in STATE_COLUMNS)
#: Columns of the one-hot forecast step appended per rollout step (:func:`with_step`).
STEP_NAMES: Final = tuple(f"step_{k}" for k in range(1, MAX_HORIZON_H + 1))
#: Every column of the actor's ``state`` input, in order.
INPUT_NAMES: Final = STATE_NAMES + STEP_NAMES
#: Columns whose sign flips when a track is mirrored across its forward axis.
RIGHT_HANDED: Final = ("velocity_right", "turn_rate_right")
#: Order of the priors in the actor's ``priors_km`` input.
PRIOR_NAMES: Final = ("constant_velocity", "dead_reckoning", "stay_put")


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

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def priors_en_km(self) -> FloatArray:
        """``[B, 3, 2]`` (east, north) km of the three priors (:data:`PRIOR_NAMES`)."""
        zero = np.zeros_like(self.cv_move_en_km)
        return np.stack([self.cv_move_en_km, self.dr_move_en_km, zero], axis=1)

    def subset(self, index: npt.NDArray[np.bool_] | npt.NDArray[np.int64]) -> StateBatch:
        """The rows selected by a mask or index array."""
        return StateBatch(
            self.values[index], self.cv_move_en_km[index], self.dr_move_en_km[index],
            self.from_sog[index],
        )  # fmt: skip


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

    # Turn rate: signed angle between the moves of the last two half hours, to starboard > 0.
    east, north = to_local_km(lat[:, -1:], lon[:, -1:], lat, lon)
    xy = np.stack([east, north], axis=-1)
    half = FINE_PER_HOUR // 2
    a = xy[:, -1 - half] - xy[:, -1 - 2 * half]
    c = xy[:, -1] - xy[:, -1 - half]
    cross = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
    dot = np.sum(a * c, axis=-1)
    turning = (np.linalg.norm(a, axis=-1) >= MIN_TURN_MOVE_KM) & (
        np.linalg.norm(c, axis=-1) >= MIN_TURN_MOVE_KM
    )
    turn_right = np.where(turning, -np.degrees(np.arctan2(cross, dot)) / 0.5, 0.0)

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
    return StateBatch(
        values=values, cv_move_en_km=cv_move, dr_move_en_km=velocity, from_sog=from_sog
    )


def with_step(values: npt.NDArray[np.float32], step: int) -> npt.NDArray[np.float32]:
    """``[B, len(INPUT_NAMES)]``: state vectors and the one-hot of (0-based) forecast ``step``."""
    assert 0 <= step < MAX_HORIZON_H, f"step must be in 0..{MAX_HORIZON_H - 1}, got {step}"
    onehot = np.zeros((values.shape[0], MAX_HORIZON_H), np.float32)
    onehot[:, step] = 1.0
    return np.concatenate([values.astype(np.float32), onehot], axis=1)


def priors_in_frame(state: StateBatch, heading_en: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """``[B, 3, 2]`` (right, forward) km of the three priors in the frames ``heading_en`` [B, 2]."""
    return to_frame(state.priors_en_km(), heading_en).astype(np.float32)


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
