"""Cleaning: every rule on hand-built tracks with known answers, and the fast chain filter
against a plain reference loop."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.geodesy import destination, haversine_km, implied_speed_kn
from training.data.cleaning import (
    DROP_REASONS,
    BBox,
    CleaningConfig,
    Fixes,
    clean,
    sequential_filter,
)
from training.data.readers import read_noaa

MMSI = 367_000_001


def frame(**cols: list[float] | list[int] | list[float | None]) -> pl.DataFrame:
    """A raw-report frame; ``mmsi`` defaults to one vessel."""
    n = len(cols["t_s"])
    data: dict[str, object] = {"mmsi": [MMSI] * n, **cols}
    schema = {
        "mmsi": pl.Int64,
        "t_s": pl.Int64,
        "lat": pl.Float64,
        "lon": pl.Float64,
        "sog_kn": pl.Float64,
        "cog_deg": pl.Float64,
        "heading_deg": pl.Float64,
        "vessel_type": pl.Int16,
    }
    return pl.DataFrame(data, schema={k: schema[k] for k in data})


def straight_track(n: int, dt_s: int = 60, speed_kn: float = 10.0, course_deg: float = 45.0):
    """Positions of a vessel sailing a great circle at constant speed from (40 N, 70 W)."""
    t = np.arange(n) * dt_s + 1_600_000_000
    dist_km = speed_kn * 1.852 * (t - t[0]) / 3600.0
    lat, lon = destination(40.0, -70.0, course_deg, dist_km)
    return t, lat, lon


def test_not_available_and_out_of_range_positions_are_dropped_by_reason() -> None:
    df = frame(
        t_s=[0, 60, 120, 180, 240, 300],
        lat=[40.0, 91.0, 40.0, -95.0, None, 40.0],
        lon=[-70.0, -70.0, 181.0, -70.0, -70.0, 190.0],
    )
    result = clean(df)
    assert len(result.fixes) == 1
    assert result.drops["position_not_available"] == 2
    assert result.drops["position_out_of_range"] == 2
    assert result.drops["position_missing"] == 1
    assert sum(result.drops.values()) == result.rows_in - len(result.fixes)


def test_field_sentinels_become_nan_without_dropping_the_report() -> None:
    df = frame(
        t_s=[0, 600, 1200, 1800],
        lat=[40.0, 40.0, 40.0, 40.0],
        lon=[-70.0, -70.0, -70.0, -70.0],
        sog_kn=[102.3, 5.0, -1.0, 0.0],
        cog_deg=[360.0, 90.0, 10.0, 400.0],
        heading_deg=[511.0, 90.0, 10.0, 360.0],
    )
    result = clean(df)
    assert len(result.fixes) == 4
    np.testing.assert_array_equal(np.isnan(result.fixes.sog_kn), [True, False, True, False])
    np.testing.assert_array_equal(np.isnan(result.fixes.cog_deg), [True, False, False, True])
    np.testing.assert_array_equal(np.isnan(result.fixes.heading_deg), [True, False, False, True])
    assert result.nulled["sog_not_available"] == 1
    assert result.nulled["sog_out_of_range"] == 1
    assert result.nulled["cog_not_available"] == 1
    assert result.nulled["heading_not_available"] == 1


def test_sog_over_30_knots_is_dropped() -> None:
    df = frame(t_s=[0, 3600], lat=[40.0, 40.0], lon=[-70.0, -70.0], sog_kn=[30.0, 30.1])
    result = clean(df)
    assert result.fixes.t_s.tolist() == [0]
    assert result.drops["sog_over_max"] == 1


def test_a_5_km_jump_is_removed_and_the_track_continues() -> None:
    t, lat, lon = straight_track(30)
    jump_lat, jump_lon = destination(lat[12], lon[12], 135.0, 5.0)
    lat, lon = lat.copy(), lon.copy()
    lat[12], lon[12] = jump_lat, jump_lon
    assert haversine_km(lat[11], lon[11], lat[12], lon[12]) > 4.9
    result = clean(frame(t_s=t.tolist(), lat=lat.tolist(), lon=lon.tolist()))
    assert result.drops["implied_speed"] == 1
    assert 12 not in ((result.fixes.t_s - t[0]) // 60).tolist()
    assert len(result.fixes) == 29


def test_implied_speed_is_measured_from_the_previous_kept_fix() -> None:
    # Two jump fixes next to each other: J1 -> J2 is slow, but both are far from the kept A.
    t, lat, lon = straight_track(10)
    lat, lon = lat.copy(), lon.copy()
    for k in (4, 5):
        lat[k], lon[k] = destination(lat[k], lon[k], 90.0, 8.0)
    assert implied_speed_kn(t[4], lat[4], lon[4], t[5], lat[5], lon[5]) < 30.0
    result = clean(frame(t_s=t.tolist(), lat=lat.tolist(), lon=lon.tolist()))
    assert (result.fixes.t_s - t[0]).tolist() == [0, 60, 120, 180, 360, 420, 480, 540]
    assert result.drops["implied_speed"] == 2


def test_a_track_that_moved_away_is_accepted_once_the_speed_from_the_anchor_is_possible() -> None:
    # A stationary vessel, then a fix 5 km away; staying there, it is accepted once 5 km in the
    # elapsed time is <= 30 kn, i.e. 5 km / 55.56 km/h = 324 s after the last kept fix.
    lat2, lon2 = destination(40.0, -70.0, 0.0, 5.0)
    t = [0, 60, 120, 240, 330, 420]
    lat = [40.0, 40.0, float(lat2), float(lat2), float(lat2), float(lat2)]
    lon = [-70.0, -70.0, float(lon2), float(lon2), float(lon2), float(lon2)]
    result = clean(frame(t_s=t, lat=lat, lon=lon))
    assert result.fixes.t_s.tolist() == [0, 60, 420]


def test_the_chain_restarts_after_a_gap_over_one_hour() -> None:
    far_lat, far_lon = destination(40.0, -70.0, 90.0, 500.0)
    t = [0, 60, 60 + 3601, 60 + 3661]
    lat = [40.0, 40.0, float(far_lat), float(far_lat)]
    lon = [-70.0, -70.0, float(far_lon), float(far_lon)]
    result = clean(frame(t_s=t, lat=lat, lon=lon))
    assert result.fixes.t_s.tolist() == t
    no_reset = clean(frame(t_s=t, lat=lat, lon=lon), CleaningConfig(reset_after_gap_s=1e9))
    assert no_reset.fixes.t_s.tolist() == [0, 60]


def test_vessels_never_interact_even_when_rows_interleave() -> None:
    t, lat, lon = straight_track(6)
    other_lat, other_lon = destination(lat, lon, 90.0, 300.0)
    df = pl.DataFrame(
        {
            "mmsi": [MMSI, MMSI + 1] * 6,
            "t_s": np.repeat(t, 2),
            "lat": np.column_stack([lat, other_lat]).ravel(),
            "lon": np.column_stack([lon, other_lon]).ravel(),
        }
    )
    result = clean(df)
    assert len(result.fixes) == 12
    assert result.fixes.mmsi.tolist() == [MMSI] * 6 + [MMSI + 1] * 6


def test_course_flip_within_10_s_is_dropped_relative_to_the_last_kept_fix() -> None:
    base = [0, 3, 6, 30, 33]
    cog = [10.0, 200.0, 15.0, 200.0, 210.0]
    df = frame(t_s=base, lat=[40.0] * 5, lon=[-70.0] * 5, cog_deg=cog, sog_kn=[0.1] * 5)
    result = clean(df)
    # 3 s: 190 deg turn -> dropped; 6 s: 5 deg from the kept 10 deg -> kept; 30 s: 24 s after
    # the last kept fix -> kept; 33 s: 10 deg from 200 deg -> kept.
    assert result.fixes.t_s.tolist() == [0, 6, 30, 33]
    assert result.drops["course_flip"] == 1


def test_course_flip_across_north_and_with_unknown_cog() -> None:
    df = frame(
        t_s=[0, 5, 10, 15],
        lat=[40.0] * 4,
        lon=[-70.0] * 4,
        cog_deg=[355.0, 5.0, 360.0, 100.0],  # 360 = not available -> NaN: never a flip
    )
    result = clean(df)
    assert result.fixes.t_s.tolist() == [0, 5, 10]  # 5 -> 100 deg within 10 s drops t=15
    assert result.drops["course_flip"] == 1


def test_duplicate_timestamps_keep_the_first_report() -> None:
    df = frame(t_s=[60, 0, 60], lat=[40.0, 40.0, 40.01], lon=[-70.0, -70.0, -70.0])
    result = clean(df)
    assert result.fixes.t_s.tolist() == [0, 60]
    assert result.fixes.lat.tolist() == [40.0, 40.0]
    assert result.drops["duplicate_timestamp"] == 1


def test_vessel_type_filter_uses_each_vessels_most_frequent_type() -> None:
    df = pl.DataFrame(
        {
            "mmsi": [1_000_000_01, 1_000_000_01, 1_000_000_01, 200_000_002, 300_000_003],
            "t_s": [0, 60, 120, 0, 0],
            "lat": [40.0] * 5,
            "lon": [-70.0] * 5,
            "vessel_type": [70, None, 70, 60, None],
        },
        schema_overrides={"vessel_type": pl.Int16},
    )
    result = clean(df)
    assert result.fixes.mmsi.tolist() == [100_000_001] * 3
    assert result.drops["vessel_type"] == 2
    assert len(clean(df, CleaningConfig(vessel_types=None)).fixes) == 5
    # A source without types is not filtered at all.
    assert len(clean(df.drop("vessel_type")).fixes) == 5


def test_invalid_mmsi_is_dropped() -> None:
    df = pl.DataFrame(
        {
            "mmsi": [0, 12_345_678, 1_000_000_000, MMSI],
            "t_s": [0] * 4,
            "lat": [40.0] * 4,
            "lon": [-70.0] * 4,
        }
    )
    result = clean(df)
    assert result.fixes.mmsi.tolist() == [MMSI]
    assert result.drops["mmsi_invalid"] == 3


def test_bbox_filter_and_a_box_across_the_antimeridian() -> None:
    df = frame(t_s=[0, 4000, 8000], lat=[10.0, 10.0, 10.0], lon=[179.5, -179.5, 0.0])
    result = clean(df, CleaningConfig(bbox=BBox(179.0, 0.0, -179.0, 20.0)))
    assert result.fixes.lon.tolist() == [179.5, -179.5]
    assert result.drops["outside_bbox"] == 1
    box = BBox(-75.0, 35.0, -65.0, 45.0)
    assert box.contains(np.array([40.0, 50.0]), np.array([-70.0, -70.0])).tolist() == [True, False]


def test_every_drop_counted_once_on_a_real_noaa_file(ais_data) -> None:
    raw = read_noaa(ais_data / "marinecadastre_2024-12-31_excerpt.csv")
    result = clean(raw, CleaningConfig(vessel_types=None))
    assert set(result.drops) == set(DROP_REASONS)
    assert sum(result.drops.values()) == raw.height - len(result.fixes)
    assert result.drops["mmsi_invalid"] >= 1  # the file holds MMSI 0
    f = result.fixes
    assert np.all(np.diff(f.mmsi) >= 0)
    same = f.mmsi[1:] == f.mmsi[:-1]
    assert np.all(np.diff(f.t_s)[same] > 0)
    assert np.nanmax(f.sog_kn) <= 30.0
    assert np.all(np.isnan(f.heading_deg) | (f.heading_deg < 360))


def _reference_chain(group_start: np.ndarray, violates, restart) -> np.ndarray:
    """The rule written as the plain loop it is, for comparison."""
    keep = np.ones(group_start.size, np.bool_)
    anchor = -1
    for j in range(group_start.size):
        if group_start[j]:
            anchor = j
            continue
        if not restart(anchor, j) and violates(anchor, j):
            keep[j] = False
        else:
            anchor = j
    return keep


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2),
            st.integers(1, 900),
            st.floats(-0.2, 0.2),
            st.floats(-0.2, 0.2),
        ),
        min_size=1,
        max_size=60,
    )
)
def test_fast_chain_filter_equals_the_reference_loop(
    steps: list[tuple[int, int, float, float]],
) -> None:
    vessel = np.array([s[0] for s in steps])
    order = np.argsort(vessel, kind="stable")
    vessel = vessel[order]
    dt = np.array([s[1] for s in steps])[order]
    t = np.cumsum(dt).astype(np.int64)
    lat = 40.0 + np.cumsum([s[2] for s in steps])[order] * 0.1
    lon = -70.0 + np.cumsum([s[3] for s in steps])[order] * 0.1
    fixes = Fixes(
        mmsi=vessel.astype(np.int64) + MMSI,
        t_s=t,
        lat=lat,
        lon=lon,
        sog_kn=np.full(t.size, np.nan),
        cog_deg=np.full(t.size, np.nan),
        heading_deg=np.full(t.size, np.nan),
        vessel_type=np.full(t.size, -1, np.int16),
        nav_status=np.full(t.size, -1, np.int16),
    )
    from training.data.cleaning import _group_start, _implied_speed_rule

    bad, violates, restart = _implied_speed_rule(fixes.t_s, fixes.lat, fixes.lon, 30.0, 600.0)
    start = _group_start(fixes.mmsi)
    fast = sequential_filter(start, bad, violates, restart)
    slow = _reference_chain(start, violates, restart)
    np.testing.assert_array_equal(fast, slow)
    # And the rule itself: every kept fix is reachable at <= 30 kn from the kept fix before it.
    kt, klat, klon, kv = t[fast], lat[fast], lon[fast], vessel[fast]
    same = kv[1:] == kv[:-1]
    short = np.diff(kt) <= 600
    speed = implied_speed_kn(kt[:-1], klat[:-1], klon[:-1], kt[1:], klat[1:], klon[1:])
    assert np.all(speed[same & short] <= 30.0 + 1e-9)
    assert not math.isnan(float(speed.sum())) or speed.size == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 8)), min_size=1, max_size=80))
def test_of_duplicate_timestamps_the_first_report_in_file_order_is_kept(
    rows: list[tuple[int, int]],
) -> None:
    df = pl.DataFrame(
        {
            "mmsi": [MMSI + v for v, _ in rows],
            "t_s": [t * 3600 for _, t in rows],  # hours apart: no speed or course rule applies
            "lat": [40.0] * len(rows),
            "lon": [-70.0 + k * 1e-6 for k in range(len(rows))],  # the row number, recoverable
        }
    )
    result = clean(df)
    seen: dict[tuple[int, int], int] = {}
    for k, (v, t) in enumerate(rows):
        seen.setdefault((MMSI + v, t * 3600), k)
    expected = sorted(seen.items())
    assert list(zip(result.fixes.mmsi.tolist(), result.fixes.t_s.tolist(), strict=True)) == [
        key for key, _ in expected
    ]
    rows_kept = np.round((result.fixes.lon + 70.0) / 1e-6).astype(int).tolist()
    assert rows_kept == [k for _, k in expected]
    assert result.drops["duplicate_timestamp"] == len(rows) - len(seen)
