"""The calibration report's replays of live recalibration: the served rule (``live_scale``, a
quantile of error / sidecar radius) and adaptive conformal inference (simulated only)."""

from __future__ import annotations

import numpy as np

from service.core.uncertainty import RECALIBRATION_BOUNDS
from training.evaluation.calibration_report import ACI_BOUNDS, aci_multiplier, live_scale


def _stream(n: int, miss_rate: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    origin = 3600.0 * np.arange(n, dtype=np.float64)
    radius = np.ones((n, 1))
    # error / radius is uniform on [0, 1 / (1 - miss_rate)]: a share miss_rate lands outside.
    errors = rng.uniform(0, 1.0 / (1.0 - miss_rate), size=(n, 1))
    return errors, radius, origin


def test_aci_leaves_a_calibrated_radius_alone_and_widens_an_overconfident_one() -> None:
    errors, radius, origin = _stream(4000, 0.10)
    m = aci_multiplier(errors, radius, origin, 0.05)
    assert abs(float(np.median(m[1000:])) - 1.0) < 0.1
    errors, radius, origin = _stream(4000, 0.40, seed=1)
    m = aci_multiplier(errors, radius, origin, 0.05)
    covered = errors[1000:, 0] <= radius[1000:, 0] * m[1000:, 0]
    assert 0.86 <= float(covered.mean()) <= 0.94
    assert np.all(m >= ACI_BOUNDS[0] - 1e-12) and np.all(m <= ACI_BOUNDS[1] + 1e-12)


def test_aci_only_uses_points_that_had_come_true() -> None:
    n = 50
    origin = 3600.0 * np.arange(n, dtype=np.float64)
    radius = np.ones((n, 2))
    errors = np.full((n, 2), 5.0)  # every point misses
    m = aci_multiplier(errors, radius, origin, 0.05)
    # The 1 h point of the forecast issued at t comes true at t + 1 h, the 2 h point at t + 2 h:
    # the forecast issued at i h has seen i (1 h) and i - 1 (2 h) misses, each log m += 0.045.
    i = np.arange(n)
    want_1 = np.minimum(np.exp(0.045 * i), ACI_BOUNDS[1])
    want_2 = np.minimum(np.exp(0.045 * np.maximum(i - 1, 0)), ACI_BOUNDS[1])
    np.testing.assert_allclose(m[:, 0], want_1, rtol=1e-9)
    np.testing.assert_allclose(m[:, 1], want_2, rtol=1e-9)
    assert np.all(aci_multiplier(errors, radius, origin, 0.0) == 1.0)


def _busy_stream(per_hour: int, hours: int, miss_rate: float) -> tuple[np.ndarray, ...]:
    """``per_hour`` forecasts every hour, error / radius uniform on [0, 1 / (1 - miss_rate)]."""
    rng = np.random.default_rng(2)
    origin = np.repeat(3600.0 * np.arange(hours, dtype=np.float64), per_hour)
    radius = np.ones((origin.size, 1))
    errors = rng.uniform(0, 1.0 / (1.0 - miss_rate), size=(origin.size, 1))
    return errors, radius, origin


def test_the_live_recalibration_reads_only_what_had_come_true_within_its_window() -> None:
    n = 120
    origin = 3600.0 * np.arange(n, dtype=np.float64)
    radius = np.ones((n, 1))
    errors = (np.arange(n, dtype=np.float64) + 1.0)[:, None] / 100.0  # ratio (i + 1) / 100
    m = live_scale(errors, radius, origin, window=60)
    # Forecast i has seen the 1 h points of forecasts 0 .. i - 1: the sidecar below 50 of them.
    assert np.all(m[:50, 0] == 1.0)
    for i in (50, 80, 119):
        seen = errors[max(0, i - 60) : i, 0]  # the 60 most recent come true
        rank = int(np.ceil((seen.size + 1) * 0.9))
        assert m[i, 0] == np.clip(np.sort(seen)[rank - 1], *RECALIBRATION_BOUNDS)


def test_at_a_busy_centre_the_live_recalibration_holds_where_aci_swings() -> None:
    """200 forecasts an hour whose sidecar radius covers 60 %: the served rule (a quantile of
    error / sidecar radius) covers about 90 % in every hour from the third on; ACI, stepping on
    the misses of forecasts served before its steps took effect, swings to its upper bound and
    back every hour."""
    errors, radius, origin = _busy_stream(200, 48, 0.40)
    m = live_scale(errors, radius, origin)
    late = origin >= 3 * 3600.0
    covered = errors[late, 0] <= radius[late, 0] * m[late, 0]
    assert 0.86 <= float(covered.mean()) <= 0.94
    assert float(np.ptp(m[late, 0])) < 0.2
    aci = aci_multiplier(errors, radius, origin, 0.05)
    hour = (origin // 3600).astype(int)

    def hourly(scale: np.ndarray) -> np.ndarray:
        inside = errors[:, 0] <= radius[:, 0] * scale[:, 0]
        return np.array([inside[hour == h].mean() for h in range(3, 48)])

    assert np.all((hourly(m) > 0.8) & (hourly(m) < 0.98))
    swing = hourly(aci)
    assert swing.min() < 0.75 and swing.max() == 1.0  # alternate hours all out, all in
    assert np.isclose(aci[late, 0].max(), ACI_BOUNDS[1])
