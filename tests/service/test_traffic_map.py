"""Traffic map: a hand-built lane seen from a vessel on it, coverage, storage, rotations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from service.core.geodesy import KM_PER_DEG, from_local_km
from service.core.traffic_map import (
    C_MAP,
    CHANNELS,
    VELOCITY_SCALE_KMH,
    TrafficMap,
    TrafficMapConfig,
    TrafficMapError,
)

DENSITY, V_RIGHT, V_FORWARD, LANE_C, LANE_S = range(C_MAP)
#: Patch of 16 x 16 cells of 2 km: samples the 2 km level of the pyramid.
N, SPAN_KM = 16, 16.0
CELL_KM = 2 * SPAN_KM / N


def lane(
    lat0: float,
    lon0: float,
    bearing_deg: float,
    speed_kmh: float,
    *,
    half_length_km: float = 60.0,
    step_km: float = 0.1,
    two_way: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``step_km`` along a straight lane through (lat0, lon0), with velocities."""
    s = np.arange(-half_length_km, half_length_km + 1e-9, step_km)
    b = np.radians(bearing_deg)
    ue, un = np.sin(b), np.cos(b)
    lat, lon = from_local_km(lat0, lon0, s * ue, s * un)
    ve = np.full(s.size, speed_kmh * ue)
    vn = np.full(s.size, speed_kmh * un)
    if two_way:
        lat, lon = np.concatenate([lat, lat]), np.concatenate([lon, lon])
        ve, vn = np.concatenate([ve, -ve]), np.concatenate([vn, -vn])
    return lat, lon, ve, vn


def heading_of(bearing_deg: float) -> np.ndarray:
    b = np.radians(bearing_deg)
    return np.array([[np.sin(b), np.cos(b)]])


def centres_km() -> np.ndarray:
    return (np.arange(N) + 0.5) * CELL_KM - SPAN_KM


def test_lane_lies_along_the_forward_axis_of_a_vessel_sailing_it() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 60.0, 20.0))
    p = tmap.patch([40.0], [-70.0], heading_of(60.0), grid_n=N, span_km=SPAN_KM)
    assert p.shape == (1, C_MAP, N, N) and p.dtype == np.float32
    dens = p[0, DENSITY]
    # The lane is the centre columns, every forward row; nothing beyond the diagonal lane's
    # staircase of map cells and the bilinear footprint (about two cells).
    right = centres_km()
    assert (dens[:, np.abs(right) <= CELL_KM].max(axis=1) > 0).all()
    assert dens[:, np.abs(right) > 2.5 * CELL_KM].max() == 0.0
    # Along the lane, traffic moves forward at 20 km/h, nothing sideways; the lane axis is forward.
    w = dens / dens.sum()
    assert np.sum(w * p[0, V_FORWARD]) * VELOCITY_SCALE_KMH == pytest.approx(20.0 * 0.75, rel=0.3)
    core = dens > 0.5 * dens.max()
    # Inside the lane core, bilinear weights alone scale velocity down; direction is exact.
    assert np.allclose(p[0, V_RIGHT][core], 0.0, atol=1e-3)
    assert (p[0, V_FORWARD][core] > 0).all()
    assert np.allclose(p[0, LANE_C][core], p[0, V_FORWARD][core], rtol=1e-2)
    assert np.allclose(p[0, LANE_S][core], 0.0, atol=1e-3)


def test_vessel_against_the_lane_and_across_it() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 0.0, 20.0))
    against = tmap.patch([40.0], [-70.0], heading_of(180.0), grid_n=N, span_km=SPAN_KM)[0]
    core = against[DENSITY] > 0.5 * against[DENSITY].max()
    assert (against[V_FORWARD][core] < 0).all()
    assert (against[LANE_C][core] > 0).all()  # the lane's axis is still the forward axis
    across = tmap.patch([40.0], [-70.0], heading_of(90.0), grid_n=N, span_km=SPAN_KM)[0]
    on_lane_rows = np.abs(centres_km()) <= CELL_KM
    assert (across[DENSITY][on_lane_rows, :].max(axis=0) > 0).all()
    assert across[DENSITY][~on_lane_rows, :].max() == 0.0
    core = across[DENSITY] > 0.5 * across[DENSITY].max()
    # Heading east, northbound traffic comes from the left: v_right < 0, lane axis crosswise.
    assert (across[V_RIGHT][core] < 0).all()
    assert np.allclose(across[V_FORWARD][core], 0.0, atol=1e-3)
    assert (across[LANE_C][core] < 0).all()


def test_two_way_lane_keeps_its_axis_where_mean_velocity_cancels() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 30.0, 20.0, two_way=True))
    p = tmap.patch([40.0], [-70.0], heading_of(30.0), grid_n=N, span_km=SPAN_KM)[0]
    core = p[DENSITY] > 0.5 * p[DENSITY].max()
    assert np.allclose(p[V_FORWARD][core], 0.0, atol=1e-3)
    assert (p[LANE_C][core] * VELOCITY_SCALE_KMH > 5.0).all()


def test_outside_the_map_every_channel_is_exactly_zero() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 0.0, 20.0))
    far_lat, far_lon = from_local_km(40.0, -70.0, 300.0, 0.0)
    lat = [float(far_lat), 10.0, float("nan"), 40.0]
    lon = [float(far_lon), 100.0, -70.0, -69.0]  # the last: 85 km east, inside the box
    heading = np.tile([[0.0, 1.0]], (4, 1))
    p = tmap.patch(lat, lon, heading, grid_n=N, span_km=SPAN_KM)
    assert p.shape == (4, C_MAP, N, N)
    assert np.all(p == 0.0)
    assert not tmap.covers(lat, lon).any()
    assert tmap.covers([40.0], [-70.0]).all()


def test_a_batch_is_the_stack_of_single_vessels() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 45.0, 15.0))
    lat = np.array([40.0, 40.05, 39.9])
    lon = np.array([-70.0, -70.02, -70.1])
    heading = np.array([[0.6, 0.8], [0.0, 1.0], [-1.0, 0.0]])
    batch = tmap.patch(lat, lon, heading)
    for i in range(3):
        one = tmap.patch(lat[i : i + 1], lon[i : i + 1], heading[i : i + 1])
        np.testing.assert_allclose(batch[i : i + 1], one, atol=1e-6)


def test_antimeridian_lane_is_one_lane() -> None:
    tmap = TrafficMap.build(*lane(10.0, 179.95, 90.0, 20.0))
    west = TrafficMap.build(*lane(10.0, 20.0, 90.0, 20.0))
    a = tmap.patch([10.0], [179.95], heading_of(90.0), grid_n=N, span_km=SPAN_KM)
    b = west.patch([10.0], [20.0], heading_of(90.0), grid_n=N, span_km=SPAN_KM)
    assert (a[0, DENSITY] > 0).sum() == (b[0, DENSITY] > 0).sum() > 0
    np.testing.assert_allclose(a, b, atol=0.05)


def test_save_load_round_trip_hash_and_determinism(tmp_path: Path) -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 20.0, 20.0))
    path = tmp_path / "map.npz"
    tmap.save(path)
    again = TrafficMap.load(path)
    assert again.content_sha256 == tmap.content_sha256
    lat, lon = np.array([40.0, 40.1]), np.array([-70.0, -69.95])
    heading = np.array([[0.0, 1.0], [0.6, -0.8]])
    np.testing.assert_array_equal(tmap.patch(lat, lon, heading), again.patch(lat, lon, heading))
    assert tmap.to_bytes() == TrafficMap.build(*lane(40.0, -70.0, 20.0, 20.0)).to_bytes()
    other = TrafficMap.build(*lane(40.0, -70.0, 21.0, 20.0))
    assert other.content_sha256 != tmap.content_sha256
    assert path.stat().st_size < 100_000


def test_a_tampered_file_fails_its_content_hash(tmp_path: Path) -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 20.0, 20.0))
    path = tmp_path / "map.npz"
    tmap.save(path)
    with np.load(path) as data:
        arrays = {k: np.array(data[k]) for k in data.files}
    arrays["values_0"][0, 0] += 1.0
    np.savez_compressed(path, **arrays)
    with pytest.raises(TrafficMapError, match="content hash"):
        TrafficMap.load(path)
    path.write_bytes(b"not a zip file")
    with pytest.raises(TrafficMapError, match="unreadable"):
        TrafficMap.load(path)


def test_cell_cap_keeps_the_most_visited_cells() -> None:
    busy = lane(40.0, -70.0, 0.0, 20.0, half_length_km=3.0, step_km=0.01)
    quiet = lane(40.5, -70.0, 90.0, 20.0, half_length_km=30.0, step_km=0.5)
    points = [np.concatenate([a, b]) for a, b in zip(busy, quiet, strict=True)]
    tmap = TrafficMap.build(*points, config=TrafficMapConfig(max_cells=10))
    assert tmap.n_cells == 10
    assert tmap.covers([40.0], [-70.0]).all()
    assert not tmap.covers([40.5], [-70.0]).any()


def test_unknown_velocity_counts_in_density_only() -> None:
    lat, lon, ve, vn = lane(40.0, -70.0, 0.0, 20.0)
    tmap = TrafficMap.build(lat, lon, np.full_like(ve, np.nan), vn)
    p = tmap.patch([40.0], [-70.0], heading_of(0.0), grid_n=N, span_km=SPAN_KM)[0]
    assert p[DENSITY].max() > 0
    assert np.all(p[1:] == 0.0)
    assert CHANNELS[0] == "density"


@settings(max_examples=40, deadline=None)
@given(
    bearing=st.floats(0.0, 360.0),
    lat0=st.floats(-60.0, 60.0),
    lon0=st.floats(-180.0, 180.0),
    speed=st.floats(5.0, 40.0),
)
def test_any_lane_seen_from_a_vessel_sailing_it_lies_forward(
    bearing: float, lat0: float, lon0: float, speed: float
) -> None:
    tmap = TrafficMap.build(*lane(lat0, lon0, bearing, speed))
    p = tmap.patch([lat0], [lon0], heading_of(bearing), grid_n=N, span_km=SPAN_KM)[0]
    dens = p[DENSITY]
    w = dens / dens.sum()
    right = centres_km()[None, :]
    fwd = centres_km()[:, None]
    # Mass sits on the forward axis, spread along it: rotation invariant up to the cells (the
    # vessel may sit anywhere in its map cell, so the lane's centre line is within a cell).
    assert abs(np.sum(w * right)) < 0.75 * CELL_KM
    assert np.sqrt(np.sum(w * right**2)) < 1.5 * CELL_KM
    assert np.sqrt(np.sum(w * fwd**2)) > 0.4 * SPAN_KM
    # Velocity points forward at the lane's speed (bilinear weights shrink it at the lane edge).
    vf = np.sum(w * p[V_FORWARD]) * VELOCITY_SCALE_KMH
    vr = np.sum(w * p[V_RIGHT]) * VELOCITY_SCALE_KMH
    assert 0.4 * speed < vf <= speed * 1.01
    assert abs(vr) < 0.05 * speed


@settings(max_examples=30, deadline=None)
@given(
    turn=st.floats(0.0, 360.0),
    flow_bearing=st.floats(0.0, 360.0),
    lat0=st.floats(-60.0, 60.0),
)
def test_uniform_flow_rotates_with_the_vessel(
    turn: float, flow_bearing: float, lat0: float
) -> None:
    """A uniform flow seen from any heading: velocity channels are the flow in the vessel frame."""
    rng = np.random.default_rng(0)
    e, n = rng.uniform(-30.0, 30.0, (2, 40_000))
    lat, lon = from_local_km(lat0, 0.0, e, n)
    fb = np.radians(flow_bearing)
    ve, vn = np.full(e.size, 18.0 * np.sin(fb)), np.full(e.size, 18.0 * np.cos(fb))
    tmap = TrafficMap.build(lat, lon, ve, vn)
    p = tmap.patch([lat0], [0.0], heading_of(turn), grid_n=8, span_km=8.0)[0]
    rel = np.radians(flow_bearing - turn)  # flow angle from forward, clockwise (towards right)
    assert (p[DENSITY] > 0.5).all()
    assert np.allclose(p[V_RIGHT] * VELOCITY_SCALE_KMH, 18.0 * np.sin(rel), atol=0.05)
    assert np.allclose(p[V_FORWARD] * VELOCITY_SCALE_KMH, 18.0 * np.cos(rel), atol=0.05)
    assert np.allclose(p[LANE_C] * VELOCITY_SCALE_KMH, 18.0 * np.cos(2 * rel), atol=0.05)
    assert np.allclose(p[LANE_S] * VELOCITY_SCALE_KMH, 18.0 * np.sin(2 * rel), atol=0.05)


def _reference_patch(
    tmap: TrafficMap, lat: float, lon: float, heading: np.ndarray, k: int
) -> np.ndarray:
    """Bilinear sampling of level k straight from its sorted cells (no tiles), east/north."""
    lvl = tmap._levels[k]
    grid = tmap._grid
    dense = np.zeros((lvl.height, lvl.width, C_MAP), np.float64)
    dense[lvl.keys // lvl.width, lvl.keys % lvl.width] = lvl.values
    he, hn = heading
    c = centres_km()
    right, fwd = np.meshgrid(c, c)  # [iy, ix]
    east, north = right * hn + fwd * he, -right * he + fwd * hn
    x0, y0 = grid.coords(np.array(lat), np.array(lon))
    u = x0 / lvl.scale + east / (KM_PER_DEG * np.cos(np.radians(lat)) * grid.dlon_deg * lvl.scale)
    v = y0 / lvl.scale + north / (KM_PER_DEG * grid.dlat_deg * lvl.scale)
    u, v = u - 0.5, v - 0.5
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i0, v - j0
    out = np.zeros((*u.shape, C_MAP))
    for di, wu in ((0, 1 - fu), (1, fu)):
        for dj, wv in ((0, 1 - fv), (1, fv)):
            i, j = i0 + di, j0 + dj
            inside = (i >= 0) & (i < lvl.width) & (j >= 0) & (j < lvl.height)
            cell = dense[np.clip(j, 0, lvl.height - 1), np.clip(i, 0, lvl.width - 1)]
            out += np.where(inside[..., None], cell, 0.0) * (wu * wv)[..., None]
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), bearing=st.floats(0.0, 360.0))
@example(seed=676, bearing=128.27)  # a sample below level 2's box read one row off (a5bea35)
def test_tiled_lookup_equals_a_dense_reference(seed: int, bearing: float) -> None:
    """Scattered traffic: tile edges and aprons give what a dense level array gives."""
    rng = np.random.default_rng(seed)
    e, n = rng.uniform(-25.0, 25.0, (2, 3000))
    lat, lon = from_local_km(50.0, 5.0, e, n)
    ve, vn = rng.normal(0.0, 10.0, (2, e.size))
    tmap = TrafficMap.build(lat, lon, ve, vn)
    h = heading_of(bearing)[0]
    vlat, vlon = from_local_km(50.0, 5.0, *rng.uniform(-25.0, 25.0, 2))  # to the box's edges
    for k in (0, 1, 2, 3):
        got = tmap.patch([vlat], [vlon], h[None], grid_n=N, span_km=SPAN_KM, level=k)[0]
        ref = _reference_patch(tmap, float(vlat), float(vlon), h, k)
        np.testing.assert_allclose(got[DENSITY], ref[..., 0], atol=1e-4)
        he, hn = h
        v_right = (ref[..., 1] * hn - ref[..., 2] * he) / VELOCITY_SCALE_KMH
        np.testing.assert_allclose(got[V_RIGHT], v_right, atol=1e-4)


def test_follow_lanes_turns_with_a_bending_lane() -> None:
    """A quarter circle of radius 20 km from northward to eastward; a vessel entering it heading
    north at 20 km/h follows the arc, where constant velocity runs straight on."""
    theta = np.linspace(0.0, np.pi / 2, 400)
    e, n = 20.0 - 20.0 * np.cos(theta), 20.0 * np.sin(theta)
    lat, lon = from_local_km(40.0, -70.0, e, n)
    ve, vn = 20.0 * np.sin(theta), 20.0 * np.cos(theta)
    tmap = TrafficMap.build(lat, lon, ve, vn)
    moves = tmap.follow_lanes([40.0], [-70.0], [[0.0, 20.0]], steps=1, substeps=20)
    assert moves.shape == (1, 1, 2)
    on_arc = np.array([20.0 - 20.0 * np.cos(1.0), 20.0 * np.sin(1.0)])  # 20 km along it
    assert np.linalg.norm(moves[0, 0] - on_arc) < 4.0
    assert np.linalg.norm(np.array([0.0, 20.0]) - on_arc) > 9.0  # what constant velocity misses
    # Without traffic (or stopped) it is constant velocity (or stay-put).
    far = tmap.follow_lanes([10.0, 40.0], [10.0, -70.0], [[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(far[0], [[3.0, 4.0], [6.0, 8.0], [9.0, 12.0], [12.0, 16.0]])
    np.testing.assert_allclose(far[1], 0.0)


def test_follow_lanes_keeps_direction_along_a_two_way_lane() -> None:
    tmap = TrafficMap.build(*lane(40.0, -70.0, 45.0, 20.0, two_way=True))
    b = np.radians(45.0)
    sw = tmap.follow_lanes([40.0], [-70.0], [[-10 * np.sin(b), -8 * np.cos(b)]], steps=1)
    assert sw[0, 0, 0] < -5.0 and sw[0, 0, 1] < -5.0  # south-west, not flipped
