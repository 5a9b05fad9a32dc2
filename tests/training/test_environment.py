"""The voyage MDP and augmentation on real windows: known rewards, episode lengths, own
predictions against teacher forcing, and the geometry of reflections and rotations."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.ais import HISTORY_STEPS
from service.core.features import FeatureConfig, build_features, displacements_km, encode_target
from tests.training.cnn_ppo_data import build_dataset
from training.data.dataset import Dataset, Windows, windows_at_offsets
from training.model.augment import reflect_windows, rotate_windows
from training.model.environment import VoyageEnv, reward_from_error

CFG = FeatureConfig(grid_n=32, encoding="bilinear", frame="motion", prior="constant_velocity")
H = HISTORY_STEPS + 1


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return build_dataset(tmp_path_factory.mktemp("env"))


@pytest.fixture(scope="module")
def windows(dataset: Dataset) -> Windows:
    """Real training windows with all four future hours (moving and stopped vessels)."""
    w = dataset.train
    return w.subset(np.flatnonzero(w.n_future == 4)[:200])


def test_reward_binary_and_distance_shaped() -> None:
    err = np.array([0.0, 2.9, 3.0, 6.0, 100.0])
    np.testing.assert_array_equal(
        reward_from_error(err, 3.0, "binary"), [100.0, 100.0, -100.0, -100.0, -100.0]
    )
    np.testing.assert_allclose(
        reward_from_error(err, 3.0, "distance"), [100.0, 100 * (1 - 2.9 / 3), 0.0, -100.0, -300.0]
    )
    with pytest.raises(ValueError):
        reward_from_error(err, 3.0, "huber")  # type: ignore[arg-type]


def _true_actions(env: VoyageEnv) -> np.ndarray:
    """Actions that reproduce each slot's true next move from its current window."""
    assert env._batch is not None
    k = env._k
    rows = np.arange(env.num_envs)
    lat = np.stack([env._win_lat[:, -1], env._fut_lat[rows, k]], axis=1)
    lon = np.stack([env._win_lon[:, -1], env._fut_lon[rows, k]], axis=1)
    return encode_target(env._batch, displacements_km(lat, lon)[:, 0])


@pytest.mark.parametrize("own", [True, False])
def test_perfect_actions_earn_full_reward_every_step(windows: Windows, own: bool) -> None:
    env = VoyageEnv(windows, CFG, delta_km=1.0, num_envs=32, own_predictions=own, augment=True)
    env.reset()
    for _ in range(8):
        res = env.step(_true_actions(env))
        assert res.error_km.max() < 1e-6
        assert np.all(res.reward == 100.0)


def test_the_threshold_grows_with_the_horizon(windows: Windows) -> None:
    """Hour k of an episode is judged against k * delta (an error of 1.5 delta passes at 2 h)."""
    for scaled, expected in ((True, [-100.0, 100.0]), (False, [-100.0, -100.0])):
        env = VoyageEnv(windows, CFG, 1.0, num_envs=8, augment=False, scale_delta_by_horizon=scaled)
        env.reset()
        rewards = []
        for _ in range(2):
            action = _true_actions(env) + np.array([1.5, 0.0])  # 1.5 km to the side
            res = env.step(action)
            assert np.allclose(res.error_km, 1.5, atol=0.01)
            rewards.append(float(res.reward.mean()))
        assert rewards == expected


def test_episodes_last_the_available_future_hours(dataset: Dataset) -> None:
    w = dataset.train
    env = VoyageEnv(w, CFG, delta_km=3.0, num_envs=64, seed=5)
    env.reset()
    n_steps = env._n_steps.copy()
    lengths = np.zeros(64, np.int64)
    alive = np.ones(64, bool)
    for step in range(1, 5):
        res = env.step(np.zeros((64, 2)))
        assert np.all(res.horizon_h[alive] == step)
        lengths[alive & res.done] = step
        alive &= ~res.done
    np.testing.assert_array_equal(lengths, n_steps)
    assert np.isin(n_steps, [1, 2, 3, 4]).all()


def test_own_predictions_enter_the_window_teacher_forcing_uses_the_truth(
    windows: Windows,
) -> None:
    own = VoyageEnv(windows, CFG, 3.0, num_envs=16, own_predictions=True, augment=False, seed=2)
    tf = VoyageEnv(windows, CFG, 3.0, num_envs=16, own_predictions=False, augment=False, seed=2)
    own.reset()
    tf.reset()
    action = np.full((16, 2), 4.0)  # a deliberate error of ~5.7 km per hour
    truth_lat = tf._fut_lat[:, 0].copy()
    own.step(action)
    tf.step(action)
    np.testing.assert_allclose(tf._win_lat[:, -1], truth_lat)
    assert np.all(np.abs(own._win_lat[:, -1] - truth_lat) > 0) or np.all(
        np.abs(own._win_lon[:, -1] - tf._win_lon[:, -1]) > 0
    )
    # Second step: the errors compound with own predictions only.
    r_own = own.step(action)
    r_tf = tf.step(action)
    assert r_own.error_km.mean() > r_tf.error_km.mean()


def test_reflection_mirrors_the_motion_frame_maps(windows: Windows) -> None:
    mirrored = reflect_windows(windows, np.ones(len(windows), bool), CFG)
    a = build_features(windows.lat[:, :H], windows.lon[:, :H], CFG)
    b = build_features(mirrored.lat[:, :H], mirrored.lon[:, :H], CFG)
    # Right becomes left: the column axis of every map flips; forward and the prior's forward stay.
    np.testing.assert_allclose(b.maps, a.maps[..., ::-1], atol=1e-5)
    np.testing.assert_allclose(b.prior_km[:, 1], a.prior_km[:, 1], atol=1e-6)
    # Hour lengths (speeds) are unchanged, also for the future points, and twice is identity.
    d0 = np.linalg.norm(displacements_km(windows.lat, windows.lon), axis=-1)
    d1 = np.linalg.norm(displacements_km(mirrored.lat, mirrored.lon), axis=-1)
    np.testing.assert_allclose(d1, d0, atol=1e-6)
    twice = reflect_windows(mirrored, np.ones(len(windows), bool), CFG)
    np.testing.assert_allclose(twice.lat, windows.lat, atol=1e-9)
    np.testing.assert_allclose(twice.lon, windows.lon, atol=1e-9)


def test_rotation_changes_north_up_maps_but_not_motion_frame_maps(windows: Windows) -> None:
    angle = np.full(len(windows), np.pi / 2)
    turned = rotate_windows(windows, angle, np.ones(len(windows), bool))
    motion_a = build_features(windows.lat[:, :H], windows.lon[:, :H], CFG)
    motion_b = build_features(turned.lat[:, :H], turned.lon[:, :H], CFG)
    moving = np.linalg.norm(motion_a.prior_km, axis=-1) > 1.0
    np.testing.assert_allclose(motion_b.maps[moving], motion_a.maps[moving], atol=1e-5)
    north = FeatureConfig(grid_n=32, encoding="bilinear", frame="north", prior="none")
    na = build_features(windows.lat[:, :H], windows.lon[:, :H], north).maps
    nb = build_features(turned.lat[:, :H], turned.lon[:, :H], north).maps
    # A quarter turn counter-clockwise of the moves: east -> north, i.e. the raster turns too.
    np.testing.assert_allclose(nb, np.rot90(na, k=1, axes=(-1, -2)), atol=1e-5)
    assert not np.allclose(nb, na, atol=1e-3)


def test_start_offsets_add_windows_of_the_same_voyages(dataset: Dataset) -> None:
    import polars as pl

    pts = dataset.points.filter(pl.col("split") == "train")
    one = windows_at_offsets(pts, [0])
    three = windows_at_offsets(pts, [0, 20, 40])
    assert len(one) == len(dataset.train)
    assert len(three) > 2 * len(one)
    assert set(np.unique(three.voyage_idx)) == set(np.unique(one.voyage_idx))
    t_origin = three.t_s[:, HISTORY_STEPS]
    minutes = ((t_origin - t_origin.min()) // 60) % 60
    assert len(np.unique(minutes)) > 1
