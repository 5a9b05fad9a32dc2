"""bench_gate_variants: the variant gates' extra priors and inputs on tracks with known answers."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from service.core.geodesy import from_local_km, haversine_km
from service.core.priors import LEAD_S
from tests.benchmarks.loader import load_benchmark
from training.baselines.prior_gate import PriorGate, PriorGateConfig
from training.evaluation.comparison import SampleSet

REPO = Path(__file__).resolve().parents[2]


def _bench():
    return load_benchmark("bench_gate_variants")


def _straight(n: int, speed_km_h: float = 20.0) -> SampleSet:
    """``n`` straight north-easterly runs at ``speed_km_h`` (the truth: they go on)."""
    hours = np.arange(-10, 5, dtype=float)
    lead_h = -np.array([0.0, 1.0, 2.0, 3.0]) - LEAD_S / 3600.0
    step = speed_km_h / np.sqrt(2.0)
    lat, lon = from_local_km(45.0, -70.0, step * hours, step * hours)
    lead_lat, lead_lon = from_local_km(45.0, -70.0, step * lead_h, step * lead_h)

    def rep(a: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(a, np.float64)[None, :], n, axis=0)

    return SampleSet(
        name="straight",
        hist_lat=rep(lat[:11]),
        hist_lon=rep(lon[:11]),
        sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan),
        true_lat=rep(lat[11:]),
        true_lon=rep(lon[11:]),
        groups=np.arange(n),
        lead_lat=rep(lead_lat),
        lead_lon=rep(lead_lon),
    )


@pytest.mark.parametrize("kind", ["mean2", "mean3", "kalman"])
def test_the_smoothed_velocity_prior_continues_a_straight_run(kind: str) -> None:
    bench = _bench()
    s = _straight(2)
    gate = bench.make_gate(kind, 0, kalman_q=1.0)
    assert gate.n_priors == 4 and gate.n_features == PriorGate.n_features + 3
    priors = gate.prior_positions(s, 4)
    assert priors.shape == (2, 4, 4, 2)
    # The fourth prior is the run itself (20 km/h to the north-east), as constant velocity is
    # (to 1 %: that one repeats the last hour in degrees, this one in the origin's plane).
    assert np.allclose(priors[:, 3], priors[:, 0], rtol=0.01)
    feats = gate.features(s)
    assert feats.shape == (2, gate.n_features)
    # Its back-test from 1, 2 and 3 h before the origin lands on the origin.
    assert np.allclose(feats[:, -3:], 0.0, atol=0.01)


@pytest.mark.parametrize("hours", [2, 3])
def test_the_centroid_prior_holds_the_mean_of_the_last_hours(hours: int) -> None:
    bench = _bench()
    s = _straight(2, speed_km_h=20.0)
    gate = bench.make_gate(f"centroid{hours}", 0, kalman_q=1.0)
    assert gate.n_priors == 4 and gate.n_features == PriorGate.n_features + 3
    priors = gate.prior_positions(s, 4)
    assert priors.shape == (2, 4, 4, 2)
    # The mean of the last hours + 1 hourly positions of a straight run lies hours / 2 behind the
    # origin, at every horizon (the prior holds it).
    behind_km = np.linalg.norm(priors[:, 3], axis=-1)
    assert np.allclose(behind_km, 20.0 * hours / 2, rtol=0.01)
    assert np.allclose(priors[:, 3].sum(axis=-1), -20.0 * hours / 2 * np.sqrt(2.0), rtol=0.01)
    # Its back-test from L hours before the origin misses by L + hours / 2 hours of the run.
    feats = gate.features(s)
    want = np.log1p(20.0 * (np.array([1.0, 2.0, 3.0]) + hours / 2))
    assert np.allclose(feats[:, -3:], want, rtol=0.01)


def test_the_path_inputs_are_the_speed_along_the_track() -> None:
    bench = _bench()
    s = _straight(1, speed_km_h=20.0)
    gate = bench.make_gate("path", 0, kalman_q=1.0)
    feats = gate.features(s)
    assert feats.shape == (1, PriorGate.n_features + 2)
    assert feats[0, -2:] == pytest.approx([np.log1p(20.0), np.log1p(20.0)], rel=0.01)


def test_a_variant_gate_fits_and_forecasts_like_the_gate() -> None:
    bench = _bench()
    s = _straight(40)
    gate = bench.make_gate("mean3", 1, kalman_q=1.0)
    gate.config = PriorGateConfig(seed=1, epochs=20, patience=5)
    gate.fit_samples(s)
    lat, lon = gate.predict_samples(s, 4)
    assert lat.shape == (40, 4)
    # Every prior but stay-put is right here, so the fitted blend is close to the truth.
    assert haversine_km(lat, lon, s.true_lat, s.true_lon).max() < 20.0
    with pytest.raises(SystemExit, match="--variants"):
        bench.main(["--variants", "mean3"])


def test_the_density_counts_other_vessels_reporting_nearby_in_the_look_back() -> None:
    bench = _bench()
    raw = object.__new__(bench.RawReports)
    lat0, lon0 = 40.0, -74.0
    # Vessel 1 is the one asked about; 2 is 1 km away twice; 3 is 1 km away but too early;
    # 4 is 20 km away; 5 reported 1 km away after the origin.
    near_lat, near_lon = from_local_km(lat0, lon0, 1.0, 0.0)
    far_lat, far_lon = from_local_km(lat0, lon0, 20.0, 0.0)
    rows = [
        (1_000.0, lat0, lon0, 1),
        (1_400.0, near_lat, near_lon, 2),
        (1_500.0, near_lat, near_lon, 2),
        (300.0, near_lat, near_lon, 3),
        (1_500.0, far_lat, far_lon, 4),
        (2_000.0, near_lat, near_lon, 5),
    ]
    rows.sort()
    raw.t_s = np.array([r[0] for r in rows])
    raw.lat = np.array([r[1] for r in rows])
    raw.lon = np.array([r[2] for r in rows])
    raw.mmsi = np.array([r[3] for r in rows])
    assert raw.count_near(1_600.0, lat0, lon0, 1) == 1  # vessel 2 only, counted once
    got = bench.traffic_density({"f": raw}, ["f", "f"], np.array([1_600.0, 2_000.0]),
                                np.array([lat0, lat0]), np.array([lon0, lon0]),
                                np.array([1, 2]))  # fmt: skip
    # Vessel 2 at 2,000 s: 5 counts, and 1's report (at 1,000 s) is too old.
    assert got.tolist() == [1.0, 1.0]
    s = _straight(3)
    gate = bench.make_gate("density", 0, 1.0, {s.name: np.array([0.0, 3.0, 8.0])})
    feats = gate.features(s)
    assert feats.shape == (3, PriorGate.n_features + 1)
    assert feats[:, -1] == pytest.approx(np.log1p([0.0, 3.0, 8.0]))


def _shuttle_fine(period_h: float, run_km: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """A ferry's 10 h fine track (5-minute points, the origin last) on a ``run_km`` north-south
    run with a round trip of ``period_h``: a triangle wave, at the south end at the origin."""
    t_h = np.arange(-120, 1) / 12.0
    phase = np.mod(t_h, period_h) / period_h
    north = run_km * (1.0 - np.abs(2.0 * phase - 1.0))
    lat, lon = from_local_km(40.7, -74.0, np.zeros_like(north), north)
    return lat[None, :], lon[None, :]


def test_the_shuttle_prior_repeats_the_last_round_trip() -> None:
    bench = _bench()
    lat, lon = _shuttle_fine(3.0)
    target, match = bench.shuttle_prior(lat, lon, 4)
    assert match[0] == pytest.approx(0.0, abs=1e-6)
    north = target[0, :, 1]
    # 1 h after the origin it is where it was 2 h before it (10 km up the run), at 3 h back at
    # the origin, at 4 h where it was 1 h after the origin.
    assert north == pytest.approx([10.0, 10.0, 0.0, 10.0], abs=0.05)
    assert np.abs(target[0, :, 0]).max() < 0.01


def test_the_shuttle_prior_is_stay_put_at_one_hour_on_a_straight_run() -> None:
    bench = _bench()
    hours = np.arange(-120, 1) / 12.0
    lat, lon = from_local_km(45.0, -70.0, 0.0 * hours, 20.0 * hours)
    target, match = bench.shuttle_prior(lat[None, :], lon[None, :], 4)
    # The shortest lag (1 h) matches best; the prior repeats the last hour's position.
    assert match[0] == pytest.approx(20.0, rel=0.01)
    assert np.abs(target[0]).max() < 0.01


def test_the_shuttle_gate_adds_one_prior_and_four_inputs() -> None:
    bench = _bench()
    lat, lon = _shuttle_fine(3.0)
    s = dataclasses.replace(
        _straight(2), fine_lat=np.repeat(lat, 2, axis=0), fine_lon=np.repeat(lon, 2, axis=0)
    )
    for variant, priors in (("shuttle", 4), ("centroid3+shuttle", 5)):
        gate = bench.make_gate(variant, 0, kalman_q=1.0)
        assert gate.n_priors == priors
        assert gate.n_features == PriorGate.n_features + 3 * (priors - 3) + 1
        assert gate.prior_positions(s, 4).shape == (2, priors, 4, 2)
        feats = gate.features(s)
        assert feats.shape == (2, gate.n_features)
        # The shuttle's back-test from 1, 2 and 3 h before lands on the origin; it matched.
        assert np.allclose(feats[:, -4:], 0.0, atol=0.01)


def test_the_home_prior_goes_back_to_where_the_vessel_sat_longest() -> None:
    bench = _bench()
    t_h = np.arange(-120, 1) / 12.0
    # At its berth 6 km south of the origin for the first 6 h, then 1.5 km/h north for 4 h.
    north = np.where(t_h <= -4.0, -6.0, -6.0 + 1.5 * (t_h + 4.0))
    lat, lon = from_local_km(40.7, -74.0, np.zeros_like(north), north)
    target, share = bench.home_prior(lat[None, :], lon[None, :], 4)
    assert target.shape == (1, 4, 2)
    # Home is the berth, to within the radius that counts as one place (the first points of the
    # run count with the berth's), and the share is at least the berth's 73 points of 121.
    assert np.allclose(target[0, :, 1], target[0, 0, 1])
    assert abs(target[0, 0, 1] + 6.0) <= bench.HOME_RADIUS_KM + 1e-6
    assert 73 / 121 <= share[0] <= 81 / 121
    # A vessel on passage has no home but where it is now (the latest of equals).
    straight_lat, straight_lon = from_local_km(45.0, -70.0, 0.0 * t_h, 20.0 * t_h)
    target, share = bench.home_prior(straight_lat[None, :], straight_lon[None, :], 2)
    assert np.abs(target).max() < 0.01 and share[0] == pytest.approx(1 / 121)


def _lane_maps(lat0: float, lon0: float):
    """Out-of-fold maps (every fold the same) of an east-west lane through (lat0, lon0): 20 km
    of points 100 m apart, sailed eastwards at 20 km/h."""
    from service.core.traffic_map import TrafficMap
    from training.data.traffic import OutOfFoldMaps

    east = np.arange(-10.0, 10.0, 0.1)
    lat, lon = from_local_km(lat0, lon0, east, np.zeros_like(east))
    tmap = TrafficMap.build(
        np.repeat(lat, 20), np.repeat(lon, 20), np.full(4000, 20.0), np.zeros(4000)
    )
    return OutOfFoldMaps(full=tmap, maps=(tmap, tmap), fold_of_voyage={})


def test_the_lanes_prior_is_constant_velocity_off_the_map_and_adds_three_inputs() -> None:
    bench = _bench()
    s = _straight(2)
    gate = bench.make_gate("lanes", 0, kalman_q=1.0, maps=_lane_maps(10.0, 0.0))
    assert gate.n_priors == 4 and gate.n_features == PriorGate.n_features + 3
    priors = gate.prior_positions(s, 4)
    # Far from the lane the prior keeps the last hour's move (constant velocity, 1 %).
    assert np.allclose(priors[:, 3], priors[:, 0], rtol=0.01)
    feats = gate.features(s)
    assert feats.shape == (2, gate.n_features)
    assert np.allclose(feats[:, -3:], 0.0, atol=0.01)
    both = bench.make_gate("centroid3+lanes", 0, kalman_q=1.0, maps=_lane_maps(10.0, 0.0))
    assert both.n_priors == 5 and both.prior_positions(s, 4).shape == (2, 5, 4, 2)


def test_the_lanes_prior_turns_onto_the_lane() -> None:
    bench = _bench()
    # A vessel on the lane heading east-north-east (30 degrees off it) at 20 km/h.
    hours = np.arange(-10, 5, dtype=float)
    e, n = 20.0 * np.cos(np.radians(30)) * hours, 20.0 * np.sin(np.radians(30)) * hours
    lat, lon = from_local_km(45.0, -70.0, e, n)
    s = dataclasses.replace(_straight(1), hist_lat=lat[None, :11], hist_lon=lon[None, :11])
    gate = bench.make_gate("lanes", 0, kalman_q=1.0, maps=_lane_maps(45.0, -70.0))
    lanes = gate.prior_positions(s, 1)[0, 3, 0]
    # It keeps its speed and ends nearer the lane's axis (north 0) than constant velocity.
    assert np.hypot(*lanes) == pytest.approx(20.0, rel=0.05)
    assert abs(lanes[1]) < 0.5 * 20.0 * np.sin(np.radians(30))
