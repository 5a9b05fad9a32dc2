"""The state vector and priors of service.core.state: hand-built tracks with known answers, and
the invariances that make it region-free (rotation, mirror)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.features import FeatureConfig, build_features
from service.core.geodesy import from_local_km, knots_to_km_per_h
from service.core.kinematics import constant_velocity, stay_put
from service.core.rollout import rollout_state
from service.core.state import (
    FINE_PER_HOUR,
    FINE_POINTS,
    FINE_STEP_S,
    INPUT_NAMES,
    RIGHT_HANDED,
    STATE_COLUMNS,
    STATE_NAMES,
    fine_track,
    priors_in_frame,
    state_vector,
    with_step,
)

CONFIG = FeatureConfig(grid_n=16, prior="none")
SCALE = np.array([c[2] for c in STATE_COLUMNS])


def track_from_moves(east_km: np.ndarray, north_km: np.ndarray, lat0: float = 40.0):
    """Fine-track positions ``[1, FINE_POINTS]`` integrating per-step local moves."""
    lat = np.empty(FINE_POINTS)
    lon = np.empty(FINE_POINTS)
    lat[0], lon[0] = lat0, -70.0
    for k in range(FINE_POINTS - 1):
        lat[k + 1], lon[k + 1] = from_local_km(lat[k], lon[k], east_km[k], north_km[k])
    return lat[None], lon[None]


def state_of(lat, lon, sog=np.nan, cog=np.nan):
    heading = build_features(lat[:, ::FINE_PER_HOUR], lon[:, ::FINE_PER_HOUR], CONFIG).heading
    return state_vector(lat, lon, np.array([sog]), np.array([cog]), heading)


def named(values: np.ndarray) -> dict[str, float]:
    return dict(zip(STATE_NAMES, (values[0] * SCALE).tolist(), strict=True))


def straight(speed_kmh: float, course_deg: float = 0.0):
    step = speed_kmh / FINE_PER_HOUR
    n = FINE_POINTS - 1
    c = np.radians(course_deg)
    return track_from_moves(np.full(n, step * np.sin(c)), np.full(n, step * np.cos(c)))


def test_a_straight_steady_track_has_the_known_state() -> None:
    lat, lon = straight(20.0, course_deg=0.0)
    s = state_of(lat, lon)
    v = named(s.values)
    assert v["velocity_forward"] == pytest.approx(20.0, rel=1e-3)
    assert v["velocity_right"] == pytest.approx(0.0, abs=1e-3)
    assert v["speed"] == pytest.approx(20.0, rel=1e-3)
    assert v["cv_speed"] == pytest.approx(20.0, rel=1e-3)
    assert v["velocity_cv_gap"] == pytest.approx(0.0, abs=1e-2)
    assert v["turn_right"] == pytest.approx(0.0, abs=1e-2)
    assert v["straightness_3h"] > 0.99 and v["straightness_10h"] > 0.99
    for h in (1, 2, 3):
        assert v[f"backtest_cv_{h}h"] == pytest.approx(0.0, abs=1e-3)
        assert v[f"backtest_dr_{h}h"] == pytest.approx(0.0, abs=1e-3)
        # stay-put started h hours ago misses by h hours of travel
        assert v[f"backtest_sp_{h}h"] == pytest.approx(np.log1p(20.0 * h), rel=1e-3)
    np.testing.assert_allclose(s.cv_move_en_km[0], [0.0, 20.0], atol=1.5e-2)
    np.testing.assert_allclose(s.dr_move_en_km[0], [0.0, 20.0], atol=1.5e-2)
    assert not s.from_sog[0]


def test_a_vessel_at_rest_has_zero_motion_and_perfect_stay_put_evidence() -> None:
    lat, lon = track_from_moves(np.zeros(FINE_POINTS - 1), np.zeros(FINE_POINTS - 1))
    v = named(state_of(lat, lon).values)
    for name in ("speed", "cv_speed", "velocity_forward", "straightness_3h", "straightness_10h"):
        assert v[name] == pytest.approx(0.0, abs=1e-6)
    for name in STATE_NAMES:
        if name.startswith("backtest_"):
            assert v[name] == pytest.approx(0.0, abs=1e-6)


def test_plausible_sog_cog_sets_the_current_velocity_and_bad_ones_are_ignored() -> None:
    lat, lon = straight(20.0, course_deg=0.0)  # moving north
    s = state_of(lat, lon, sog=12.0, cog=90.0)  # reported: 12 kn due east
    v = named(s.values)
    assert s.from_sog[0]
    assert v["speed"] == pytest.approx(float(knots_to_km_per_h(12.0)), rel=1e-6)
    # east is to starboard of a northbound vessel's motion frame
    assert v["velocity_right"] == pytest.approx(float(knots_to_km_per_h(12.0)), rel=1e-6)
    assert v["velocity_forward"] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(s.dr_move_en_km[0], [knots_to_km_per_h(12.0), 0.0], atol=1e-9)
    for sog, cog in ((102.3, 90.0), (np.nan, 90.0), (12.0, np.nan)):
        bad = state_of(lat, lon, sog=sog, cog=cog)
        assert not bad.from_sog[0]
        assert named(bad.values)["velocity_forward"] == pytest.approx(20.0, rel=1e-3)


def test_a_starboard_turn_has_a_positive_cross_track_turn() -> None:
    n = FINE_POINTS - 1
    step = 20.0 / FINE_PER_HOUR
    course = np.radians(np.linspace(0.0, 10.0 * 30.0, n))  # 30 deg per hour clockwise
    lat, lon = track_from_moves(step * np.sin(course), step * np.cos(course))
    v = named(state_of(lat, lon).values)
    # the last half hour's chord is 15 deg to starboard of the one before: 20 km/h x sin 15 deg
    want = 20.0 * np.sin(np.radians(15.0))
    assert v["turn_right"] == pytest.approx(want, rel=0.05)
    mirrored = track_from_moves(-step * np.sin(course), step * np.cos(course))
    assert named(state_of(*mirrored).values)["turn_right"] == pytest.approx(-want, rel=0.05)


def test_the_turn_of_a_slow_or_reversing_vessel_stays_within_its_speed() -> None:
    """An angle rate between two short moves is noise (a drifting vessel's 0.3 km moves gave
    hundreds of deg/h); the cross-track speed is bounded by the speed of the last half hour and
    a reversal, which has no side, gives about zero."""
    n = FINE_POINTS - 1
    rng = np.random.default_rng(3)
    heading = rng.uniform(0.0, 2.0 * np.pi, n)  # a new random course every 5 minutes
    step = 0.1  # km per 5 minutes: 1.2 km/h
    lat, lon = track_from_moves(step * np.sin(heading), step * np.cos(heading))
    v = named(state_of(lat, lon).values)
    assert abs(v["turn_right"]) <= 2.0 * 1.2 + 1e-6
    east = np.r_[np.full(n - FINE_PER_HOUR // 2, 0.0), np.full(FINE_PER_HOUR // 2, 0.0)]
    north = np.r_[np.full(n - FINE_PER_HOUR // 2, 1.0), np.full(FINE_PER_HOUR // 2, -1.0)]
    v = named(state_of(*track_from_moves(east, north)).values)
    assert v["turn_right"] == pytest.approx(0.0, abs=1e-2)


@settings(max_examples=25, deadline=None)
@given(
    speed=st.floats(1.0, 50.0),  # at rest (< 0.5 km/h) the frame is north-up by design
    turn_deg_h=st.floats(-40.0, 40.0),
    course0=st.floats(0.0, 360.0),
    rotate=st.floats(-180.0, 180.0),
    lat0=st.floats(-30.0, 30.0),
)
def test_the_state_is_invariant_to_rotation_and_mirror_flips_right_handed_columns(
    speed: float, turn_deg_h: float, course0: float, rotate: float, lat0: float
) -> None:
    n = FINE_POINTS - 1
    step = speed / FINE_PER_HOUR
    course = np.radians(course0 + np.arange(n) * turn_deg_h / FINE_PER_HOUR)

    def moves(sign: float, extra_deg: float):
        c = sign * course + np.radians(extra_deg)
        return track_from_moves(step * np.sin(c), step * np.cos(c), lat0)

    def physical(values: np.ndarray) -> np.ndarray:
        raw = values[0] * SCALE
        bt = np.array([name.startswith("backtest_") for name in STATE_NAMES])
        raw[bt] = np.expm1(raw[bt])  # km
        return raw

    # Great-circle dead reckoning against tracks integrated in local tangent frames differs by
    # up to about 0.5 % of the distance run (the great circle bends away from a rhumb line);
    # the other columns agree to within 0.2 (km/h, deg/h: the same geodesic bending).
    is_bt = np.array([name.startswith("backtest_") for name in STATE_NAMES])
    atol = np.where(is_bt, 1e-2 * speed * 3.0 + 1e-2, 0.2)
    base = physical(state_of(*moves(1.0, 0.0)).values)
    turned = physical(state_of(*moves(1.0, rotate)).values)
    assert np.all(np.abs(turned - base) <= atol), (turned - base, atol)
    mirror = physical(state_of(*moves(-1.0, 0.0)).values)
    flip = np.array([-1.0 if name in RIGHT_HANDED else 1.0 for name in STATE_NAMES])
    assert np.all(np.abs(mirror - base * flip) <= atol), (mirror - base * flip, atol)


def test_fine_track_is_anchored_at_the_latest_fix() -> None:
    t = np.array([0.0, 1000.0, 40_000.0])
    lat = np.array([10.0, 10.1, 11.0])
    lon = np.array([20.0, 20.0, 20.0])
    f_lat, _ = fine_track(t, lat, lon)
    assert f_lat.shape == (FINE_POINTS,) and f_lat[-1] == 11.0
    # the point 5 minutes before the last fix interpolates between the last two fixes
    frac = (40_000.0 - FINE_STEP_S - 1000.0) / 39_000.0
    assert f_lat[-2] == pytest.approx(10.1 + 0.9 * frac)


def test_rollout_with_one_hot_gates_reproduces_the_kinematic_baselines() -> None:
    lat, lon = straight(15.0, course_deg=30.0)
    n = FINE_POINTS - 1
    curve = np.radians(np.linspace(30.0, 120.0, n))
    lat2, lon2 = track_from_moves(1.2 * np.sin(curve), 1.2 * np.cos(curve))
    lat, lon = np.concatenate([lat, lat2]), np.concatenate([lon, lon2])
    s = state_vector(
        lat,
        lon,
        np.full(2, np.nan),
        np.full(2, np.nan),
        build_features(lat[:, ::12], lon[:, ::12], CONFIG).heading,
    )
    hist_lat, hist_lon = lat[:, ::FINE_PER_HOUR], lon[:, ::FINE_PER_HOUR]

    def pick(k: int):
        return lambda maps, state, priors: priors[:, k, :]

    cv = rollout_state(hist_lat, hist_lon, s, pick(0), CONFIG, 4)
    want = constant_velocity(hist_lat, hist_lon, 4)
    np.testing.assert_allclose(cv[0], want[0], atol=1e-6)
    np.testing.assert_allclose(cv[1], want[1], atol=1e-6)
    sp = rollout_state(hist_lat, hist_lon, s, pick(2), CONFIG, 4)
    want = stay_put(hist_lat[:, -1], hist_lon[:, -1], 4)
    np.testing.assert_allclose(sp[0], want[0], atol=1e-9)


def test_rollout_feeds_the_step_index_and_priors_in_each_rolled_frame() -> None:
    lat, lon = straight(15.0, course_deg=0.0)
    s = state_of(lat, lon)
    seen: list[tuple[np.ndarray, np.ndarray]] = []

    def right_turn(maps, state, priors):
        seen.append((state.copy(), priors.copy()))
        return np.array([[10.0, 10.0]])  # 45 deg to starboard of the frame's forward axis

    rollout_state(lat[:, ::12], lon[:, ::12], s, right_turn, CONFIG, 3)
    assert [int(np.argmax(st_[0, len(STATE_NAMES) :])) for st_, _ in seen] == [0, 1, 2]
    assert seen[0][0].shape == (1, len(INPUT_NAMES))
    # step 0: forward north, so the northbound prior is straight ahead
    np.testing.assert_allclose(seen[0][1][0, 0], [0.0, 15.0], atol=1.5e-2)
    # step 1: the frame turned 45 deg to starboard, so the northbound prior points to port
    r = 15.0 / np.sqrt(2.0)
    np.testing.assert_allclose(seen[1][1][0, 0], [-r, r], atol=5e-2)
    np.testing.assert_allclose(
        priors_in_frame(s, np.array([[0.0, 1.0]]))[0, 0], [0.0, 15.0], atol=1e-2
    )
    assert with_step(s.values, 3)[0, -1] == 1.0
