"""The calibration report's live-recalibration simulation (adaptive conformal inference)."""

from __future__ import annotations

import numpy as np

from training.evaluation.calibration_report import ACI_BOUNDS, aci_multiplier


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
