"""The prior gate baseline and the priors / back-test features it is built on (hand-built tracks
with known answers)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from service.core.geodesy import from_local_km, haversine_km
from service.core.priors import (
    LEAD_S,
    N_GATE_FEATURES,
    backtest_errors_km,
    current_velocity,
    fix_velocity,
    gate_features,
    lead_times_s,
    prior_forecasts,
    straightness,
)
from training.baselines.prior_gate import DeadReckoningFixes, PriorGate, PriorGateConfig
from training.data.dataset import make_windows
from training.evaluation.comparison import FitCache, MethodSpec, SampleSet, run_method


def _track(east_km_h: float, north_km_h: float, hours: np.ndarray, lat0: float = 40.0):
    """Positions at ``hours`` (relative to the origin) of a vessel in straight motion."""
    return from_local_km(lat0, -70.0, east_km_h * hours, north_km_h * hours)


def _straight(speed_km_h: float = 20.0, n: int = 1):
    """Hourly history [n, 11], leads [n, 4] and truth [n, 4] of a straight northbound run."""
    hist_lat, hist_lon = _track(0.0, speed_km_h, np.arange(-10, 1, dtype=float))
    lead_h = np.array([0.0, 1.0, 2.0, 3.0]) * -1.0 - LEAD_S / 3600.0
    lead_lat, lead_lon = _track(0.0, speed_km_h, lead_h)
    true_lat, true_lon = _track(0.0, speed_km_h, np.arange(1, 5, dtype=float))

    def rep(a: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(a)[None, :], n, axis=0)

    return rep(hist_lat), rep(hist_lon), rep(lead_lat), rep(lead_lon), rep(true_lat), rep(true_lon)


def test_lead_times_are_15_minutes_before_the_origin_and_each_lookback() -> None:
    assert lead_times_s([36_000.0]).tolist() == [[35_100.0, 31_500.0, 27_900.0, 24_300.0]]


def test_straight_run_priors_and_backtest() -> None:
    hl, hn, ll, ln, tl, tn = _straight(20.0)
    speed, course = fix_velocity(hl[:, -1], hn[:, -1], ll[:, 0], ln[:, 0])
    assert speed[0] == pytest.approx(20.0 / 1.852, rel=1e-3)
    assert course[0] == pytest.approx(0.0, abs=1e-3)
    p_lat, p_lon = prior_forecasts(hl, hn, speed, course, 4)
    err = haversine_km(p_lat, p_lon, tl[:, None, :], tn[:, None, :])
    # constant velocity and dead reckoning continue the run; stay-put is 20 km per hour behind
    assert err[0, 0].max() < 0.05 and err[0, 1].max() < 0.05
    assert err[0, 2] == pytest.approx([20.0, 40.0, 60.0, 80.0], rel=1e-3)
    back = backtest_errors_km(hl, hn, ll, ln)
    assert back.shape == (1, 3, 3)
    assert back[0, :2].max() < 0.05
    assert back[0, 2] == pytest.approx([20.0, 40.0, 60.0], rel=1e-3)
    s3 = straightness(hl, hn, 3)[0]
    assert s3 == pytest.approx(60.0 / 60.5, rel=1e-3)


def test_vessel_at_rest_has_zero_speed_straightness_and_stay_put_error() -> None:
    hl, hn, ll, ln, _, _ = _straight(0.0)
    feats = gate_features(hl, hn, ll, ln)
    assert feats.shape == (1, N_GATE_FEATURES)
    assert np.allclose(feats, 0.0, atol=1e-9)


def test_reported_course_replaces_the_fix_velocity_only_when_plausible() -> None:
    hl, hn, ll, ln, _, _ = _straight(20.0, n=3)
    sog = np.array([5.0, np.nan, 45.0])
    cog = np.array([90.0, 90.0, 90.0])
    speed, course = current_velocity(hl[:, -1], hn[:, -1], ll[:, 0], ln[:, 0], sog, cog)
    assert speed[0] == 5.0 and course[0] == 90.0
    assert speed[1] == pytest.approx(20.0 / 1.852, rel=1e-3)  # SOG missing
    assert speed[2] == pytest.approx(20.0 / 1.852, rel=1e-3)  # 45 kn is not plausible


def _samples(n_each: int, seed: int, name: str = "s") -> SampleSet:
    """Straight runners (truth: they go on) and shuttles hopping 5-9 km back and forth each
    hour (truth: the shuttle waits where it is), leads on the straight lines between hours."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(2 * n_each):
        hours = np.arange(-10, 5, dtype=float)
        ang = rng.uniform(0, 2 * np.pi)
        if i % 2 == 0:
            speed = rng.uniform(8, 30)
            along = speed * hours
        else:
            amp = rng.uniform(5, 9)
            along = np.where(np.arange(hours.size) % 2 == 0, 0.0, amp)
            along[11:] = along[10]  # it stays after the origin
        east, north = along * np.sin(ang), along * np.cos(ang)
        lead_at = np.array([10, 9, 8, 7]) - LEAD_S / 3600.0
        le = np.interp(lead_at, np.arange(hours.size), east)
        ln = np.interp(lead_at, np.arange(hours.size), north)
        lat0, lon0 = rng.uniform(30, 50), rng.uniform(-80, -60)
        lat, lon = from_local_km(lat0, lon0, east, north)
        lead_lat, lead_lon = from_local_km(lat0, lon0, le, ln)
        rows.append((lat, lon, lead_lat, lead_lon, i))
    lat = np.array([r[0] for r in rows])
    lon = np.array([r[1] for r in rows])
    return SampleSet(
        name=name,
        hist_lat=lat[:, :11],
        hist_lon=lon[:, :11],
        sog_kn=np.full(len(rows), np.nan),
        cog_deg=np.full(len(rows), np.nan),
        true_lat=lat[:, 11:],
        true_lon=lon[:, 11:],
        groups=np.array([r[4] for r in rows]),
        lead_lat=np.array([r[2] for r in rows]),
        lead_lon=np.array([r[3] for r in rows]),
    )


def _rmse(lat: np.ndarray, lon: np.ndarray, s: SampleSet) -> np.ndarray:
    d = haversine_km(lat, lon, s.true_lat, s.true_lon)
    return np.sqrt((d**2).mean(axis=0))


def test_gate_learns_which_prior_each_kind_of_vessel_needs() -> None:
    train, test = _samples(150, seed=1), _samples(50, seed=2)
    gate = PriorGate(PriorGateConfig(epochs=200, patience=200, seed=0))
    gate.fit_samples(train)
    lat, lon = gate.predict_samples(test, 4)
    gate_rmse = _rmse(lat, lon, test)
    speed, course = fix_velocity(
        test.hist_lat[:, -1], test.hist_lon[:, -1], test.lead_lat[:, 0], test.lead_lon[:, 0]
    )
    p_lat, p_lon = prior_forecasts(test.hist_lat, test.hist_lon, speed, course, 4)
    best_single = min(_rmse(p_lat[:, k], p_lon[:, k], test).max() for k in range(3))
    # every single prior is wrong for one of the two kinds; the gate tells them apart
    assert gate_rmse.max() < 0.25 * best_single
    w = gate.weights(gate.features(test))
    assert w[1::2, :, 2].mean() > 0.8  # shuttles: stay-put
    assert w[0::2, :, 2].mean() < 0.2  # runners: a moving prior
    assert gate.log.n_fit + gate.log.n_val == len(train)


def test_dead_reckoning_from_the_fixes_continues_a_straight_run() -> None:
    hl, hn, ll, ln, tl, tn = _straight(25.0, n=2)
    s = SampleSet("s", hl, hn, np.full(2, np.nan), np.full(2, np.nan), tl, tn, np.arange(2), ll, ln)
    lat, lon = DeadReckoningFixes().predict_samples(s, 4)
    assert haversine_km(lat, lon, tl, tn).max() < 0.05


def test_run_method_fits_lead_methods_on_training_samples_and_skips_sets_without_leads(
    tmp_path,
) -> None:
    train, test = _samples(20, seed=3, name="train"), _samples(5, seed=4, name="test")
    bare = SampleSet(
        "bare", test.hist_lat, test.hist_lon, test.sog_kn, test.cog_deg, test.true_lat,
        test.true_lon, test.groups,
    )  # fmt: skip
    spec = MethodSpec(
        "prior gate",
        lambda: PriorGate(PriorGateConfig(epochs=5, patience=5)),
        "test",
        modules=("training.baselines.prior_gate",),
        uses_leads=True,
    )
    from training.data.dataset import Windows

    run = run_method(
        spec, Windows.empty(), [test, bare], cache=FitCache(tmp_path), train_samples=train
    )
    assert sorted(run.forecasts) == ["test"]
    again = run_method(spec, Windows.empty(), [test], cache=FitCache(tmp_path), train_samples=train)
    assert again.cached
    assert np.array_equal(again.forecasts["test"][0], run.forecasts["test"][0])


def test_window_leads_are_the_points_15_minutes_before_each_hour() -> None:
    t = np.arange(0, 16 * 3600, 60)
    lat, lon = _track(0.0, 12.0, t / 3600.0)
    points = pl.DataFrame(
        {
            "voyage_idx": np.zeros(t.size, np.int32),
            "mmsi": np.full(t.size, 1, np.int64),
            "t_s": t,
            "lat": lat,
            "lon": lon,
        }
    )
    windows = make_windows(points)
    s = SampleSet.from_windows("w", windows, 4, points)
    assert s.lead_lat is not None and s.lead_lon is not None
    origin = windows.t_s[complete(windows), 10]
    want_lat, _ = _track(0.0, 12.0, lead_times_s(origin) / 3600.0)
    assert np.allclose(s.lead_lat, want_lat, atol=1e-9)


def complete(windows) -> np.ndarray:
    return np.flatnonzero(windows.n_future >= 4)
