"""Kinematic forecasts and the autoregressive rollout."""

from __future__ import annotations

import numpy as np

from service.core.features import FeatureConfig
from service.core.geodesy import destination, haversine_km
from service.core.kinematics import (
    constant_velocity,
    dead_reckoning,
    stay_put,
    stay_put_backtests_better,
)
from service.core.resample import hourly_history, interp_track
from service.core.rollout import rollout


def _straight(n: int, lat0: float = 40.0, lon0: float = -70.0, km_h: float = 18.52):
    lat, lon = destination(
        lat0, lon0, 0.0, km_h * np.arange(n)
    )  # a meridian: straight in every frame
    return lat[None, :], lon[None, :]


def test_constant_velocity_continues_a_straight_line() -> None:
    lat, lon = _straight(15)
    pla, plo = constant_velocity(lat[:, :11], lon[:, :11], 4)
    assert np.all(haversine_km(pla, plo, lat[:, 11:], lon[:, 11:]) < 0.05)


def test_zero_action_rollout_with_cv_prior_is_constant_velocity() -> None:
    lat, lon = _straight(11)
    cfg = FeatureConfig(prior="constant_velocity", frame="motion")
    rla, rlo = rollout(lat, lon, lambda m: np.zeros((m.shape[0], 2)), cfg, 4)
    cla, clo = constant_velocity(lat, lon, 4)
    assert np.allclose(rla, cla) and np.allclose(rlo, clo)


def test_stay_put_and_dead_reckoning() -> None:
    sla, slo = stay_put([1.0], [2.0], 3)
    assert sla.shape == (1, 3) and np.all(sla == 1.0) and np.all(slo == 2.0)
    dla, dlo = dead_reckoning([0.0], [0.0], [10.0], [90.0], 2)
    assert np.allclose(haversine_km(0.0, 0.0, dla, dlo), [[18.52, 37.04]], atol=1e-6)


def test_interpolation_across_the_antimeridian() -> None:
    lat, lon = interp_track([0, 100], [0.0, 1.0], [179.9, -179.9], [50.0])
    assert np.isclose(lat[0], 0.5) and np.isclose(abs(lon[0]), 180.0)


def test_hourly_history_anchors_at_the_latest_report_and_counts_continuous_hours() -> None:
    t = np.array([0.0, 1800, 3600, 7200 + 3600 * 2, 7200 + 3600 * 3])  # 2 h gap after 3600
    lat = np.arange(5, dtype=float)
    hist = hourly_history(t, lat, np.zeros(5), steps=10)
    assert hist.t_s[-1] == t[-1] and len(hist.t_s) == 11
    assert hist.history_h == 1
    full = hourly_history(np.arange(0, 36_001, 600.0), np.linspace(0, 1, 61), np.zeros(61))
    assert full.history_h == 10 and np.isclose(full.lat_deg[0], 0.0)


def test_hourly_history_tolerates_one_store_slot_missing_at_its_start() -> None:
    # The store keeps the latest fix of each 300 s slot: 10 h of reports can be held as 9 h 56 min.
    t = np.arange(240.0, 36_001, 300.0)
    hist = hourly_history(t, np.linspace(0, 1, t.size), np.zeros(t.size), steps=10)
    assert hist.history_h == 10 and hist.lat_deg[0] == 0.0  # oldest point: the first kept fix
    late = hourly_history(t[1:], np.zeros(t.size - 1), np.zeros(t.size - 1), steps=10)
    assert late.history_h == 9  # 9 h 51 min: an hour is missing, not a slot


def test_fallback_backtest_prefers_constant_velocity_on_a_straight_track() -> None:
    lat, lon = _straight(11)
    assert not stay_put_backtests_better(lat, lon, [10])[0]
    assert not stay_put_backtests_better(lat, lon, [2])[0]


def test_fallback_backtest_prefers_stay_put_for_a_shuttle_and_a_vessel_at_rest() -> None:
    # Out 11 km and back each hour (a harbour shuttle): constant velocity is 22 km off every hour.
    north_km = np.array([0.0, 11.0] * 5 + [0.0])
    lat, lon = destination(40.0, -70.0, 0.0, north_km)
    assert stay_put_backtests_better(lat[None], lon[None], [10])[0]
    # Moving, then stopped for the last 3 h: stay-put has been right since.
    north_km = np.concatenate([18.0 * np.arange(8), [18.0 * 7] * 3])
    lat, lon = destination(40.0, -70.0, 0.0, north_km)
    assert stay_put_backtests_better(lat[None], lon[None], [10])[0]


def test_fallback_backtest_needs_two_hours_and_reads_only_the_known_hours() -> None:
    north_km = np.array([0.0, 11.0] * 5 + [0.0])
    lat, lon = destination(40.0, -70.0, 0.0, north_km)
    got = stay_put_backtests_better(np.stack([lat, lat]), np.stack([lon, lon]), [0, 1])
    assert not got.any()  # under 2 h: nothing to back-test
    # The hours before history_h are padding and must not count: a straight last 2 h after a
    # shuttle that the vessel's window does not hold.
    lat2, lon2 = lat.copy(), lon.copy()
    lat2[-3:], lon2[-3:] = destination(40.0, -70.0, 0.0, np.array([30.0, 40.0, 50.0]))
    assert not stay_put_backtests_better(lat2[None], lon2[None], [2])[0]
    assert stay_put_backtests_better(lat[None], lon[None], [2])[0]
