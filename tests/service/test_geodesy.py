"""Geodesy: known distances, round trips, the antimeridian, and units pinned by value."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from service.core import geodesy
from service.core.ais import MAX_STEP_KM

lats = st.floats(-80, 80)
lons = st.floats(-180, 179.999)
moves = st.floats(-55.0, 55.0)


def test_one_degree_of_latitude_is_pi_r_over_180() -> None:
    assert np.isclose(geodesy.haversine_km(0, 0, 1, 0), 111.19500, atol=1e-4)


def test_max_step_is_30_knots_for_one_hour() -> None:
    assert np.isclose(MAX_STEP_KM, 55.56)
    assert np.isclose(geodesy.knots_to_km_per_h(30.0), 55.56)


def test_haversine_across_the_antimeridian_is_short() -> None:
    assert geodesy.haversine_km(0, 179.9, 0, -179.9) < 23.0


def test_implied_speed_in_knots() -> None:
    # 55.56 km in one hour is 30 kn; zero distance in zero time is 0 kn, a jump in zero time inf.
    lat2, lon2 = geodesy.destination(10.0, 20.0, 90.0, 55.56)
    assert np.isclose(geodesy.implied_speed_kn(0, 10.0, 20.0, 3600, lat2, lon2), 30.0)
    assert geodesy.implied_speed_kn(5, 1.0, 1.0, 5, 1.0, 1.0) == 0.0
    assert np.isinf(geodesy.implied_speed_kn(5, 1.0, 1.0, 5, 1.1, 1.0))


@given(lats, lons, moves, moves)
def test_local_frame_round_trip(lat0: float, lon0: float, east: float, north: float) -> None:
    lat, lon = geodesy.from_local_km(lat0, lon0, east, north)
    e2, n2 = geodesy.to_local_km(lat0, lon0, lat, lon)
    assert np.isclose(e2, east, atol=1e-6) and np.isclose(n2, north, atol=1e-6)


@given(lats, lons, st.floats(0, 360), st.floats(0.0, 60.0))
def test_destination_distance_and_bearing(lat: float, lon: float, brg: float, dist: float) -> None:
    lat2, lon2 = geodesy.destination(lat, lon, brg, dist)
    assert np.isclose(geodesy.haversine_km(lat, lon, lat2, lon2), dist, atol=1e-6)
    if dist > 1.0:
        got = geodesy.bearing_deg(lat, lon, lat2, lon2)
        assert np.isclose((got - brg + 180) % 360 - 180, 0.0, atol=1e-6)


def test_wrap_lon_is_the_modulo_fold_bit_for_bit_on_small_and_large_arrays() -> None:
    """The fast path for large arrays (nothing to fold: skip the modulo) gives the same bits as
    the fold itself, including -180, values just under 180, NaN and values to fold."""
    rng = np.random.default_rng(7)
    edge = np.array([-180.0, -179.99999999, 0.0, -0.0, 179.99999999, np.nan, 180.0, 540.0, -181.0])
    for values in (
        edge,
        rng.uniform(-179.999, 179.999, 5_000),
        np.concatenate([rng.uniform(-179.999, 179.999, 5_000), [190.0]]),
        np.concatenate([rng.uniform(-179.999, 179.999, 5_000), [np.nan]]),
        rng.uniform(-720.0, 720.0, (40, 50)),
        np.empty(0),
    ):
        expected = (np.asarray(values, np.float64) + 180.0) % 360.0 - 180.0
        got = geodesy.wrap_lon_deg(values)
        assert got.shape == expected.shape and got.dtype == np.float64
        assert np.array_equal(got, expected, equal_nan=True)
        assert np.array_equal(np.signbit(got), np.signbit(expected))
        assert got is not values  # a new array, never the caller's
