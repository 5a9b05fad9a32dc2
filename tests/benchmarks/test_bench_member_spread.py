"""bench_member_spread: the members' spread, the recorder around a policy, the variants' fit."""

from __future__ import annotations

import numpy as np

from tests.benchmarks.loader import load_benchmark


def _bench():
    return load_benchmark("bench_member_spread")


def test_the_spread_is_the_rms_distance_from_the_median_move() -> None:
    bench = _bench()
    moves = np.array([[[0.0, 0.0]], [[3.0, 4.0]], [[0.0, 0.0]]])  # [K=3, B=1, 2]
    # median (0, 0); distances 0, 5, 0 -> sqrt(25 / 3)
    np.testing.assert_allclose(bench.step_spread_km(moves), [np.sqrt(25 / 3)])
    agree = np.ones((3, 4, 2))
    np.testing.assert_allclose(bench.step_spread_km(agree), np.zeros(4))


def test_the_recorder_serves_the_policys_move_and_keeps_one_spread_per_step() -> None:
    bench = _bench()

    def served(maps, state, priors):
        return np.zeros((len(maps), 2), np.float32)

    def members(maps, state, priors):
        b = len(maps)
        return np.stack([np.zeros((b, 2)), np.full((b, 2), 1.0), np.zeros((b, 2))])

    rec = bench.SpreadRecorder(served, members)
    x = np.zeros((5, 1), np.float32)
    for _ in range(4):
        assert rec(x, x, x).shape == (5, 2)
    spread = rec.take()
    assert spread.shape == (5, 4)
    np.testing.assert_allclose(spread, np.sqrt(2 / 3))
    assert rec.worst_median_gap_km == 0.0
    assert rec.take().shape == (0, 0)


def test_the_fit_covers_its_own_windows_and_the_monotone_q_never_falls() -> None:
    bench = _bench()
    rng = np.random.default_rng(0)
    scale = np.ones((999, 4))
    err = np.abs(rng.normal(size=(999, 4))) * np.array([1.0, 2.0, 1.0, 3.0])
    bound = np.full_like(err, 1e9)
    got = bench.fit_and_score(err, scale, err, scale, bound)
    # q_3 < q_2 here, and each radius row is made non-decreasing as served: >= 90 %
    assert got["quantile"][2] < got["quantile"][1]
    assert all(c >= 0.9 for c in got["coverage"])
    mono = bench.fit_and_score(err, scale, err, scale, bound, monotone_q=True)
    assert mono["quantile"] == list(np.maximum.accumulate(got["quantile"]))
    # the 30 kn bound caps the radius: nothing is covered beyond it
    tight = bench.fit_and_score(err, scale, err, scale, np.zeros_like(err))
    assert tight["mean_radius_km"] == [0.0] * 4
    assert tight["coverage"] == [float(np.mean(err[:, k] <= 0)) for k in range(4)]


def test_every_variant_has_a_label_and_a_scale() -> None:
    bench = _bench()
    ev, sp = np.full((2, 4), 2.0), np.full((2, 4), 1.0)
    got = {label: (scale(ev, sp), mono) for label, scale, mono in bench.variants([1.0, 3.0])}
    assert list(got) == [
        "reach_straight (shipped)",
        "+ 1 x spread",
        "+ 3 x spread",
        "spread only",
        "q non-decreasing",
    ]
    np.testing.assert_allclose(got["reach_straight (shipped)"][0], 2.5)
    np.testing.assert_allclose(got["+ 3 x spread"][0], 5.5)
    np.testing.assert_allclose(got["spread only"][0], 1.5)
    assert got["q non-decreasing"][1] and not got["+ 1 x spread"][1]
