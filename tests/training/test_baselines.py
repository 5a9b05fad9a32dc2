"""Baselines on hand-built tracks with known answers, and the neural baselines' contracts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from service.core.features import FeatureConfig
from service.core.geodesy import destination, from_local_km, haversine_km
from service.core.kinematics import constant_velocity, dead_reckoning
from training.baselines import (
    ConstantVelocity,
    DeadReckoning,
    Forecaster,
    GreyGM11,
    KalmanCV,
    NeuralForecaster,
    NeuralTrainConfig,
    PolynomialExtrapolation,
    StayPut,
    classical_baselines,
    neural_baselines,
)
from training.baselines.base import future, history, one_step_targets
from training.baselines.gcn import chain_adjacency
from training.baselines.grey import gm11_fit, gm11_forecast, grey_forecast_km
from training.baselines.kalman import kalman_cv_forecast_km
from training.baselines.neural import sequence_inputs
from training.baselines.polynomial import GRID as POLY_GRID
from training.baselines.polynomial import polynomial_forecast_km
from training.data.dataset import WINDOW_POINTS, Windows

torch.set_num_threads(1)


def _windows(lat: np.ndarray, lon: np.ndarray, sog: np.ndarray | None = None) -> Windows:
    s = lat.shape[0]
    return Windows(
        t_s=np.tile(np.arange(WINDOW_POINTS) * 3600.0, (s, 1)),
        lat=lat,
        lon=lon,
        sog_kn=np.full(s, np.nan) if sog is None else sog,
        cog_deg=np.full(s, np.nan) if sog is None else np.zeros(s),
        voyage_idx=np.arange(s, dtype=np.int64) // 4,
        mmsi=np.arange(s, dtype=np.int64),
        n_future=np.full(s, 4, np.int64),
    )


def _meridian_tracks(samples: int = 24, seed: int = 0) -> Windows:
    """Vessels steaming due north or south at constant speed: straight in every local frame."""
    rng = np.random.default_rng(seed)
    lat0 = rng.uniform(-40, 40, samples)
    lon0 = rng.uniform(-170, 170, samples)
    km_h = rng.uniform(2.0, 40.0, samples) * rng.choice([-1.0, 1.0], samples)
    lat, lon = destination(lat0[:, None], lon0[:, None], 0.0, km_h[:, None] * np.arange(15))
    return _windows(lat, lon)


def _turning_tracks(samples: int = 240, seed: int = 0) -> Windows:
    """Vessels on constant-rate turns with a little position noise (learnable corrections)."""
    rng = np.random.default_rng(seed)
    lat = np.empty((samples, WINDOW_POINTS))
    lon = np.empty((samples, WINDOW_POINTS))
    for i in range(samples):
        speed, turn = rng.uniform(5, 25), rng.uniform(-25, 25)
        course = rng.uniform(0, 360)
        la, lo = rng.uniform(30, 50), rng.uniform(-80, -60)
        for k in range(WINDOW_POINTS):
            lat[i, k], lon[i, k] = la, lo
            e = speed * np.sin(np.radians(course))
            n = speed * np.cos(np.radians(course))
            la, lo = (float(v) for v in from_local_km(la, lo, e, n))
            course += turn
    lat += rng.normal(0, 0.002, lat.shape)
    return _windows(lat, lon)


def _max_error_km(method: Forecaster, w: Windows, steps: int = 4) -> float:
    la, lo = history(w)
    pl, pn = method.predict(la, lo, w.sog_kn, w.cog_deg, steps)
    tl, tn = future(w, steps)
    return float(np.max(haversine_km(pl, pn, tl, tn)))


def test_every_method_implements_the_forecaster_protocol() -> None:
    methods = classical_baselines() + neural_baselines(FeatureConfig(grid_n=8))
    assert all(isinstance(m, Forecaster) for m in methods)
    assert len({m.name for m in methods}) == len(methods)


@pytest.mark.parametrize("method", [ConstantVelocity(), KalmanCV(), PolynomialExtrapolation()])
def test_linear_methods_are_exact_on_straight_lines(method: Forecaster) -> None:
    w = _meridian_tracks()
    method.fit(w)
    assert _max_error_km(method, w) < 1e-6


def test_kalman_forecast_continues_any_straight_line_whatever_the_noise_setting() -> None:
    t = np.arange(11.0)
    east = 3.0 + 7.5 * t[None, :] * np.array([[1.0], [-0.5]])
    north = -2.0 + 4.0 * t[None, :] * np.array([[1.0], [2.0]])
    for q in (1e-3, 1.0, 1e3):
        pe, pn = kalman_cv_forecast_km(east, north, 4, q)
        hours = 10.0 + np.arange(1, 5)
        assert np.allclose(pe, 3.0 + 7.5 * hours * np.array([[1.0], [-0.5]]), atol=1e-9)
        assert np.allclose(pn, -2.0 + 4.0 * hours * np.array([[1.0], [2.0]]), atol=1e-9)


def test_tuned_kalman_smooths_noisy_straight_tracks_better_than_constant_velocity() -> None:
    rng = np.random.default_rng(3)
    clean = _meridian_tracks(200, seed=3)
    noisy = _windows(clean.lat + rng.normal(0, 0.01, clean.lat.shape), clean.lon)
    kalman = KalmanCV()
    kalman.fit(noisy)
    la, lo = history(noisy)
    tl, tn = future(clean, 4)
    kl, kn = kalman.predict(la, lo, noisy.sog_kn, noisy.cog_deg, 4)
    cl, cn = constant_velocity(la, lo, 4)
    k_err = np.sqrt(np.mean(haversine_km(kl, kn, tl, tn) ** 2))
    c_err = np.sqrt(np.mean(haversine_km(cl, cn, tl, tn) ** 2))
    assert k_err < 0.5 * c_err
    assert kalman.q < 1.0, "noisy measurements of straight tracks call for little process noise"


def test_polynomial_fit_is_exact_on_polynomials_of_its_degree() -> None:
    t = np.arange(11.0)
    values = (1.0 + 2.0 * t - 0.3 * t**2)[None, :]
    pred = polynomial_forecast_km(values, 4, degree=2, points=6)
    future_t = 10.0 + np.arange(1, 5)
    assert np.allclose(pred, 1.0 + 2.0 * future_t - 0.3 * future_t**2, atol=1e-9)
    assert all(d + 1 <= m <= 11 for d, m in POLY_GRID)


def test_gm11_recovers_the_closed_form_coefficients_of_an_exponential() -> None:
    r, c = 1.05, 5.0
    x0 = c * r ** np.arange(1, 9, dtype=float)[None, :]
    a, b = gm11_fit(x0)
    # For x0(k) = C r^k the grey equation holds exactly with a = -2(r-1)/(r+1), b = 2Cr/(r+1).
    assert np.isclose(a[0], -2 * (r - 1) / (r + 1), rtol=1e-10)
    assert np.isclose(b[0], 2 * c * r / (r + 1), rtol=1e-10)
    pred = gm11_forecast(x0, 3)[0]
    truth = c * r ** np.arange(9, 12, dtype=float)
    # GM(1,1)'s known small bias on exponentials: the growth ratio is exp(2(r-1)/(r+1)) ~ r.
    assert np.allclose(pred[1:] / pred[:-1], np.exp(2 * (r - 1) / (r + 1)), rtol=1e-12)
    assert np.allclose(pred, truth, rtol=1e-3)


def test_gm11_keeps_a_stationary_vessel_in_place() -> None:
    still = np.full((2, 11), 0.0)
    for shift in (1.0, 1000.0):
        assert np.allclose(grey_forecast_km(still, 4, 8, 4, shift), 0.0, atol=1e-9)
    w = _windows(np.full((6, 15), 40.0), np.full((6, 15), -70.0))
    grey = GreyGM11()
    grey.fit(w)
    assert _max_error_km(grey, w) < 1e-6


def test_stay_put_and_dead_reckoning_wrap_the_service_kinematics() -> None:
    w = _meridian_tracks(6)
    la, lo = history(w)
    sl, sn = StayPut().predict(la, lo, w.sog_kn, w.cog_deg, 3)
    assert np.all(sl == la[:, -1:]) and np.all(sn == lo[:, -1:])
    sog = np.array([10.0, np.nan, 5.0, 0.0, 12.0, 8.0])
    cog = np.array([90.0, 10.0, np.nan, 0.0, 180.0, 45.0])
    dl, dn = DeadReckoning().predict(la, lo, sog, cog, 2)
    known = np.isfinite(sog) & np.isfinite(cog)
    assert np.all(np.isnan(dl[~known])) and np.all(np.isfinite(dl[known]))
    el, en = dead_reckoning(la[known, -1], lo[known, -1], sog[known], cog[known], 2)
    assert np.allclose(dl[known], el) and np.allclose(dn[known], en)


def test_chain_adjacency_is_symmetric_normalised_with_self_loops() -> None:
    a = chain_adjacency(3).numpy()
    expected = np.array(
        [
            [1 / 2, 1 / np.sqrt(6), 0.0],
            [1 / np.sqrt(6), 1 / 3, 1 / np.sqrt(6)],
            [0.0, 1 / np.sqrt(6), 1 / 2],
        ]
    )
    assert np.allclose(a, expected, atol=1e-7)


def test_sequence_inputs_put_the_origin_at_zero_and_scale_moves() -> None:
    disp = np.tile([[0.0, 5.0]], (1, 10, 1))
    seq = sequence_inputs(disp, np.array([[0.0, 1.0]]), scale_km=50.0)
    assert seq.shape == (1, 10, 4)
    assert np.allclose(seq[0, :, :2], [0.0, 0.1])
    # The last move starts 5 km behind the origin; the first 50 km behind (divided by 10 * 50).
    assert np.allclose(seq[0, -1, 2:], [0.0, -5.0 / 500.0])
    assert np.allclose(seq[0, 0, 2:], [0.0, -50.0 / 500.0])


class _Zero(nn.Module):
    def __init__(self, _config: FeatureConfig) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], 2) * self.bias


@pytest.mark.parametrize("kind", ["maps", "sequence"])
def test_a_zero_correction_network_rolls_out_as_constant_velocity(kind: str) -> None:
    cfg = FeatureConfig(grid_n=8, prior="constant_velocity")
    model = NeuralForecaster("zero", _Zero, kind, cfg)  # type: ignore[arg-type]
    w = _turning_tracks(12)
    la, lo = history(w)
    pl, pn = model.predict(la, lo, w.sog_kn, w.cog_deg, 4)
    cl, cn = constant_velocity(la, lo, 4)
    assert np.allclose(pl, cl, atol=1e-9) and np.allclose(pn, cn, atol=1e-9)


def test_neural_baselines_forecast_shapes_and_a_short_fit_reduces_the_loss() -> None:
    cfg = FeatureConfig(grid_n=8)
    train = _turning_tracks(240)
    disp, target = one_step_targets(train, cfg)
    short = NeuralTrainConfig(max_epochs=8, batch_size=32, lr=3e-3, patience=8, max_seconds=20)
    for model in neural_baselines(cfg, short):
        model.action_scale_km = float(np.sqrt(np.mean(target**2)))
        y = torch.from_numpy((target / model.action_scale_km).astype(np.float32))
        before = model._loss(disp, y)
        model.fit(train)
        after = model._loss(disp, y)
        assert after < 0.85 * before, f"{model.name}: loss {before:.3f} -> {after:.3f}"
        assert model.log.epochs >= 1 and model.log.n_val > 0 and model.log.seconds > 0
        la, lo = history(train.subset(np.arange(5)))
        pl, pn = model.predict(la, lo, np.full(5, np.nan), np.full(5, np.nan), 3)
        assert pl.shape == pn.shape == (5, 3) and np.all(np.isfinite(pl))
