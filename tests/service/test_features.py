"""Feature matrix: known cells, invariances, clipping at the edge, the antimeridian, actions."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from service.core.features import (
    FeatureConfig,
    build_features,
    decode_action,
    encode_target,
    features_from_displacements,
)
from service.core.geodesy import from_local_km

ONEHOT_NORTH = FeatureConfig(grid_n=32, encoding="onehot", frame="north", prior="none")


def _track(start_lat: float, start_lon: float, moves_en: np.ndarray) -> tuple[np.ndarray, ...]:
    lat, lon = [start_lat], [start_lon]
    for e, n in moves_en:
        la, lo = from_local_km(lat[-1], lon[-1], e, n)
        lat.append(float(la))
        lon.append(float(lo))
    return np.array([lat]), np.array([lon])


def test_known_displacement_lands_in_known_cell() -> None:
    cfg = ONEHOT_NORTH
    moves = np.tile([[10.0, -20.0]], (10, 1))
    lat, lon = _track(40.0, -70.0, moves)
    maps = build_features(lat, lon, cfg).maps
    col = int((10.0 + cfg.span_km) // cfg.cell_km)
    row = int((-20.0 + cfg.span_km) // cfg.cell_km)
    assert maps.shape == (1, 10, 32, 32)
    assert np.all(maps[0, :, row, col] == 1.0)
    assert maps.sum() == 10.0


def test_stationary_vessel_marks_the_centre() -> None:
    lat, lon = np.full((1, 11), 40.0), np.full((1, 11), -70.0)
    maps = build_features(lat, lon, ONEHOT_NORTH).maps
    assert np.all(maps[0, :, 16, 16] == 1.0)


def test_moves_beyond_the_raster_are_clipped_not_dropped() -> None:
    for cfg in (ONEHOT_NORTH, FeatureConfig(encoding="bilinear", frame="north", prior="none")):
        disp = np.array([[[500.0, -500.0]] * 10])
        maps = features_from_displacements(disp, cfg).maps
        assert np.allclose(maps.sum(axis=(2, 3)), 1.0)
        assert np.allclose(maps[0, :, 0, cfg.grid_n - 1], 1.0)


def test_antimeridian_crossing_equals_the_same_move_elsewhere() -> None:
    moves = np.tile([[15.0, 3.0]], (10, 1))
    a = build_features(*_track(10.0, 179.7, moves), ONEHOT_NORTH).maps
    b = build_features(*_track(10.0, 20.0, moves), ONEHOT_NORTH).maps
    assert np.array_equal(a, b)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-60, 60),
    st.floats(-180, 180),
    st.floats(-60, 60),
    st.floats(-180, 180),
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=10, max_size=10),
)
def test_translation_invariance(
    lat_a: float, lon_a: float, lat_b: float, lon_b: float, moves: list[tuple[float, float]]
) -> None:
    cfg = FeatureConfig(encoding="bilinear", frame="motion", prior="constant_velocity")
    m = np.array(moves)
    # The frame switches to north-up below min_heading_km: stay clear of that threshold.
    assume(abs(np.linalg.norm(m[-1]) - cfg.min_heading_km) > 1e-3)
    fa = build_features(*_track(lat_a, lon_a, m), cfg)
    fb = build_features(*_track(lat_b, lon_b, m), cfg)
    assert np.allclose(fa.maps, fb.maps, atol=1e-5)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(0, 2 * np.pi),
    st.lists(st.tuples(st.floats(-40, 40), st.floats(-40, 40)), min_size=10, max_size=10),
)
def test_motion_frame_is_rotation_invariant(theta: float, moves: list[tuple[float, float]]) -> None:
    cfg = FeatureConfig(encoding="bilinear", frame="motion", prior="constant_velocity")
    d = np.array([moves])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    fa = features_from_displacements(d, cfg)
    fb = features_from_displacements(d @ rot.T, cfg)
    if np.linalg.norm(d[0, -1]) >= cfg.min_heading_km:
        assert np.allclose(fa.maps, fb.maps, atol=1e-4)
        assert np.allclose(fa.prior_km, fb.prior_km, atol=1e-9)


def test_bilinear_weights_sum_to_one_and_locate_the_move() -> None:
    cfg = FeatureConfig(grid_n=16, encoding="bilinear", frame="north", prior="none")
    disp = np.array([[[7.3, -12.1]] * 10])
    maps = features_from_displacements(disp, cfg).maps
    assert np.allclose(maps.sum(axis=(2, 3)), 1.0)
    rows, cols = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    centre_x = ((cols + 0.5) * cfg.cell_km - cfg.span_km) * maps[0, 0]
    centre_y = ((rows + 0.5) * cfg.cell_km - cfg.span_km) * maps[0, 0]
    assert np.isclose(centre_x.sum(), 7.3) and np.isclose(centre_y.sum(), -12.1)


@given(
    st.lists(st.tuples(st.floats(-30, 30), st.floats(-30, 30)), min_size=11, max_size=11),
    st.sampled_from(["north", "motion"]),
    st.sampled_from(["none", "constant_velocity"]),
)
def test_encode_then_decode_returns_the_move(
    moves: list[tuple[float, float]], frame: str, prior: str
) -> None:
    cfg = FeatureConfig(frame=frame, prior=prior)  # type: ignore[arg-type]
    d = np.array([moves[:10]])
    target = np.array([moves[10]])
    batch = features_from_displacements(d, cfg)
    assert np.allclose(decode_action(batch, encode_target(batch, target), cfg), target, atol=1e-9)


def test_config_round_trips_through_dict() -> None:
    cfg = FeatureConfig(grid_n=24, encoding="onehot")
    assert FeatureConfig.from_dict(cfg.to_dict()) == cfg
