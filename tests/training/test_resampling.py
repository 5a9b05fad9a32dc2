"""Resampling onto whole minutes: exact interpolated values, angles, forward fill, properties."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.resample import interp_track
from tests.training.helpers import make_fixes
from training.data.cleaning import clean
from training.data.readers import read_traj, tracktable_paths
from training.data.resampling import resample
from training.data.voyages import long_voyages, segment_voyages


def one_voyage(fixes):
    return resample(fixes, segment_voyages(fixes))


def test_interpolated_minute_points_to_1e_9() -> None:
    fixes = make_fixes([30, 150], [10.0, 11.0], [20.0, 22.0], sog_kn=[4.0, 8.0])
    grid = one_voyage(fixes)
    assert grid.t_s.tolist() == [60, 120]
    np.testing.assert_allclose(grid.lat, [10.25, 10.75], atol=1e-9, rtol=0)
    np.testing.assert_allclose(grid.lon, [20.5, 21.5], atol=1e-9, rtol=0)
    np.testing.assert_allclose(grid.sog_kn, [5.0, 7.0], atol=1e-9, rtol=0)
    assert grid.n_points.tolist() == [2]


def test_grid_includes_fixes_on_whole_minutes_and_stays_inside_the_voyage() -> None:
    fixes = make_fixes([120, 300, 421], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    grid = one_voyage(fixes)
    assert grid.t_s.tolist() == [120, 180, 240, 300, 360, 420]
    np.testing.assert_allclose(grid.lat[[0, 3]], [1.0, 2.0], atol=1e-12)


def test_longitude_is_interpolated_the_short_way_across_the_antimeridian() -> None:
    fixes = make_fixes([0, 120], [0.0, 0.0], [179.5, -179.5])
    grid = one_voyage(fixes)
    np.testing.assert_allclose(grid.lon, [179.5, -180.0, -179.5], atol=1e-9)
    _, lon_ref = interp_track(fixes.t_s, fixes.lat, fixes.lon, grid.t_s)
    np.testing.assert_allclose(grid.lon, lon_ref, atol=1e-9)


def test_cog_is_interpolated_as_an_angle() -> None:
    fixes = make_fixes([0, 120], [0.0, 0.0], [0.0, 0.0], cog_deg=[350.0, 10.0])
    grid = one_voyage(fixes)
    np.testing.assert_allclose(grid.cog_deg, [350.0, 0.0, 10.0], atol=1e-9)


def test_missing_sog_uses_the_nearest_known_values_and_a_voyage_without_stays_nan() -> None:
    fixes = make_fixes(
        [0, 60, 120, 180, 240, 0, 60],
        [0.0] * 7,
        [0.0] * 7,
        mmsi=[111111111] * 5 + [222222222] * 2,
        sog_kn=[np.nan, 2.0, np.nan, 6.0, np.nan, np.nan, np.nan],
    )
    grid = one_voyage(fixes)
    np.testing.assert_allclose(grid.sog_kn[:5], [2.0, 2.0, 4.0, 6.0, 6.0], atol=1e-12)
    assert np.isnan(grid.sog_kn[5:]).all()


def test_categorical_codes_are_forward_filled() -> None:
    fixes = make_fixes(
        [0, 90, 200, 300], [0.0] * 4, [0.0] * 4, nav_status=[-1, 5, -1, 0], vessel_type=[70] * 4
    )
    grid = one_voyage(fixes)
    assert grid.t_s.tolist() == [0, 60, 120, 180, 240, 300]
    assert grid.nav_status.tolist() == [-1, -1, 5, 5, 5, 0]
    assert grid.vessel_type.tolist() == [70] * 6


def test_hourly_grid_equals_the_minute_grid_at_whole_hours() -> None:
    t = np.array([30, 2000, 5000, 9000, 11_000])
    fixes = make_fixes(t, [1.0, 1.5, 1.2, 0.7, 0.9], [179.0, 179.8, -179.9, -179.0, 179.9])
    minutes = one_voyage(fixes)
    hours = resample(fixes, segment_voyages(fixes), step_s=3600)
    at_hours = np.isin(minutes.t_s, hours.t_s)
    np.testing.assert_array_equal(minutes.t_s[at_hours], hours.t_s)
    np.testing.assert_allclose(minutes.lat[at_hours], hours.lat, atol=1e-12)
    np.testing.assert_allclose(minutes.lon[at_hours], hours.lon, atol=1e-12)


def test_real_voyages_match_the_service_interpolation_to_1e_9() -> None:
    path = tracktable_paths()[2]
    fixes = clean(read_traj(path)).fixes
    voyages = segment_voyages(fixes)
    kept = voyages.take(long_voyages(voyages, 12.0))
    grid = resample(fixes, kept)
    assert len(kept) > 0
    for v in range(len(kept)):
        a, b = kept.start[v], kept.stop[v]
        at = grid.voyage == v
        lat, lon = interp_track(fixes.t_s[a:b], fixes.lat[a:b], fixes.lon[a:b], grid.t_s[at])
        np.testing.assert_allclose(grid.lat[at], lat, atol=1e-9, rtol=0)
        dlon = (grid.lon[at] - lon + 180.0) % 360.0 - 180.0
        assert np.abs(dlon).max() < 1e-9
        assert np.all(grid.t_s[at] % 60 == 0)
        assert grid.n_points[v] == at.sum()


@settings(max_examples=120, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(1, 900), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)),
        min_size=2,
        max_size=40,
    ),
    st.floats(-80.0, 80.0),
    st.floats(-180.0, 179.99),
)
def test_resampled_points_lie_on_the_original_segments(
    steps: list[tuple[int, float, float]], lat0: float, lon0: float
) -> None:
    t = 1_600_000_007 + np.cumsum([s[0] for s in steps])
    lat = lat0 + np.cumsum([s[1] for s in steps])
    lon = (lon0 + np.cumsum([s[2] for s in steps]) + 180.0) % 360.0 - 180.0
    fixes = make_fixes(t, lat, lon)
    grid = one_voyage(fixes)
    i = np.searchsorted(t, grid.t_s, side="right") - 1
    i = np.clip(i, 0, t.size - 2)
    lat_a, lat_b = lat[i], lat[i + 1]
    dlon_ab = (lon[i + 1] - lon[i] + 180.0) % 360.0 - 180.0
    dlon_ap = (grid.lon - lon[i] + 180.0) % 360.0 - 180.0
    dlat_ab, dlat_ap = lat_b - lat_a, grid.lat - lat_a
    # On the segment: collinear with its ends (cross product 0) and between them.
    cross = dlat_ab * dlon_ap - dlon_ab * dlat_ap
    assert np.all(np.abs(cross) < 1e-9)
    dot = dlat_ab * dlat_ap + dlon_ab * dlon_ap
    length2 = dlat_ab**2 + dlon_ab**2
    assert np.all(dot >= -1e-9) and np.all(dot <= length2 + 1e-9)
    # And at the position the time says.
    frac = (grid.t_s - t[i]) / (t[i + 1] - t[i])
    np.testing.assert_allclose(grid.lat, lat_a + frac * dlat_ab, atol=1e-9, rtol=0)


def test_unknown_cog_between_known_ones_is_bridged_as_an_angle() -> None:
    fixes = make_fixes([0, 60, 120], [0.0] * 3, [0.0] * 3, cog_deg=[350.0, np.nan, 10.0])
    np.testing.assert_allclose(one_voyage(fixes).cog_deg, [350.0, 0.0, 10.0], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 1),
            st.integers(1, 400),
            st.one_of(st.just(float("nan")), st.floats(0.0, 25.0)),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_sog_with_gaps_equals_interpolating_the_known_values_of_each_voyage(
    steps: list[tuple[int, int, float]],
) -> None:
    vessel = np.sort(np.array([s[0] for s in steps]))
    t = np.cumsum([s[1] for s in steps]).astype(np.int64)
    sog = np.array([s[2] for s in steps])
    fixes = make_fixes(t, np.zeros(t.size), np.zeros(t.size), mmsi=vessel + 100_000_000, sog_kn=sog)
    voyages = segment_voyages(fixes)
    grid = resample(fixes, voyages)
    for v in range(len(voyages)):
        a, b = voyages.start[v], voyages.stop[v]
        at = grid.voyage == v
        known = ~np.isnan(sog[a:b])
        if not known.any():
            assert np.isnan(grid.sog_kn[at]).all()
            continue
        expected = np.interp(grid.t_s[at], t[a:b][known], sog[a:b][known])
        np.testing.assert_allclose(grid.sog_kn[at], expected, atol=1e-9, rtol=0)
