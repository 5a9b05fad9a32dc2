"""The CNN actor-critic: sizes by dry forward pass, bounded actions, Gaussian head, checkpoints."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from training.model.networks import (
    Actor,
    ActorCritic,
    Backbone,
    NetworkConfig,
    count_parameters,
    load_actor,
    save_actor,
    with_correction_scale,
)

torch.set_num_threads(1)


@pytest.mark.parametrize("grid_n", [16, 32, 64])
@pytest.mark.parametrize("kernels", [(2, 2), (3, 2), (3, 3), (5, 3)])
def test_every_ablation_kernel_builds_and_maps_to_two_km(
    grid_n: int, kernels: tuple[int, int]
) -> None:
    cfg = NetworkConfig(grid_n=grid_n, c1_kernel=kernels[0], c2_kernel=kernels[1])
    agent = ActorCritic(cfg)
    x = torch.rand(5, 10, grid_n, grid_n)
    action, logprob, entropy, value = agent.get_action_and_value(x)
    assert action.shape == (5, 2) and logprob.shape == (5,) and value.shape == (5,)
    assert entropy.shape == (5,)
    # C1 (stride 2, same padding) and C2 (stride 2) reduce N to about N / 4 per side.
    side = ((grid_n + 2 * (kernels[0] // 2) - kernels[0]) // 2 + 1 - kernels[1]) // 2 + 1
    assert agent.actor.backbone.n_flat == cfg.c2_channels * side * side


def test_mean_is_tanh_bounded_by_scale_km() -> None:
    cfg = NetworkConfig(grid_n=16, scale_km=7.5)
    actor = Actor(cfg)
    x = torch.rand(64, 10, 16, 16) * 10
    with torch.no_grad():
        actor.mean_head.weight.mul_(1e4)  # huge pre-activations of either sign
        out = actor(x)
        assert torch.all(out.abs() <= 7.5 + 1e-6)
        assert float(out.abs().max()) > 7.0
        actor.mean_head.weight.zero_()
        actor.mean_head.bias.fill_(50.0)
        torch.testing.assert_close(actor(x), torch.full((64, 2), 7.5))


def test_untrained_actor_trusts_the_prior() -> None:
    """The last layer starts near zero: the correction to the constant-velocity prior is small."""
    actor = Actor(NetworkConfig(grid_n=32))
    x = torch.zeros(8, 10, 32, 32)
    x[:, :, 20, 16] = 1.0
    with torch.no_grad():
        out = actor(x)
    assert float(out.abs().max()) < 0.05 * actor.config.scale_km


def test_gaussian_log_std_is_state_independent_and_log_prob_matches_formula() -> None:
    actor = Actor(NetworkConfig(grid_n=16, init_log_std=math.log(2.0)))
    x = torch.rand(3, 10, 16, 16)
    dist = actor.distribution(x)
    assert torch.allclose(dist.stddev, torch.full((3, 2), 2.0))
    a = torch.tensor([[1.0, -1.0], [0.0, 0.0], [3.0, 2.0]])
    mu = actor.mean(x).detach()
    expected = (-((a - mu) ** 2) / (2 * 4.0) - math.log(2.0) - 0.5 * math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(dist.log_prob(a).sum(-1).detach(), expected)


def test_input_scale_is_inside_the_network() -> None:
    base = NetworkConfig(grid_n=16)
    a1 = Backbone(base)
    a2 = Backbone(NetworkConfig(grid_n=16, input_scale=2.0))
    a2.load_state_dict(a1.state_dict() | {"input_scale": torch.tensor(2.0)})
    x = torch.rand(4, 10, 16, 16)
    torch.testing.assert_close(a2(x), a1(2.0 * x))


def test_warm_start_copies_actor_and_critic_backbone() -> None:
    cfg = NetworkConfig(grid_n=16)
    sup = Actor(cfg)
    with torch.no_grad():
        sup.mean_head.weight.normal_()
    agent = ActorCritic(cfg)
    agent.warm_start(sup)
    x = torch.rand(4, 10, 16, 16)
    torch.testing.assert_close(agent.actor(x), sup(x))
    for p, q in zip(agent.critic.backbone.parameters(), sup.backbone.parameters(), strict=True):
        assert torch.equal(p, q)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    actor = Actor(NetworkConfig(grid_n=16, c1_kernel=5, c2_kernel=3, hidden=32))
    with torch.no_grad():
        actor.mean_head.weight.normal_()
    save_actor(tmp_path / "a.pt", actor, {"delta_km": 3.5})
    loaded, extra = load_actor(tmp_path / "a.pt")
    assert extra == {"delta_km": 3.5}
    assert loaded.config == actor.config
    x = torch.rand(2, 10, 16, 16)
    torch.testing.assert_close(loaded(x), actor.eval()(x))
    assert count_parameters(loaded) == count_parameters(actor)


def test_prior_gate_blends_constant_velocity_into_stay_put() -> None:
    """With g = 1 and no correction the decoded move is zero (stay-put); with g = 0 it is the
    prior (constant velocity); the gate reads the last move back from the newest map exactly."""
    import numpy as np

    from service.core.features import FeatureConfig, build_features, decode_action
    from service.core.geodesy import from_local_km

    cfg = FeatureConfig(grid_n=16)
    rng = np.random.default_rng(4)
    moves = rng.uniform(-20, 20, (6, 10, 2))
    lat = np.zeros((6, 11))
    lon = np.zeros((6, 11))
    lat[:, 0], lon[:, 0] = 50.0, 3.0
    for k in range(10):
        lat[:, k + 1], lon[:, k + 1] = from_local_km(
            lat[:, k], lon[:, k], moves[:, k, 0], moves[:, k, 1]
        )
    batch = build_features(lat, lon, cfg)
    actor = Actor(NetworkConfig(grid_n=16, prior_gate=True, span_km=cfg.span_km))
    maps = torch.from_numpy(batch.maps)
    np.testing.assert_allclose(actor.last_move_km(maps).numpy(), batch.prior_km, atol=1e-4)
    assert actor.gate_head is not None
    with torch.no_grad():
        actor.mean_head.weight.zero_()
        actor.gate_head.weight.zero_()
        actor.gate_head.bias.fill_(50.0)  # g = 1
        stop = decode_action(batch, actor(maps).numpy(), cfg)
        actor.gate_head.bias.fill_(-50.0)  # g = 0
        go = decode_action(batch, actor(maps).numpy(), cfg)
    np.testing.assert_allclose(stop, 0.0, atol=1e-4)
    np.testing.assert_allclose(go, moves[:, -1], atol=1e-3)


def _track_features(moves_km: np.ndarray) -> tuple[Any, Any, torch.Tensor]:
    """Features of tracks made of the given ``[B, 10, 2]`` (east, north) hourly moves in km."""
    from service.core.features import FeatureConfig, build_features
    from service.core.geodesy import from_local_km

    cfg = FeatureConfig(grid_n=16)
    b = moves_km.shape[0]
    lat = np.zeros((b, 11))
    lon = np.zeros((b, 11))
    lat[:, 0], lon[:, 0] = 50.0, 3.0
    for k in range(10):
        lat[:, k + 1], lon[:, k + 1] = from_local_km(
            lat[:, k], lon[:, k], moves_km[:, k, 0], moves_km[:, k, 1]
        )
    batch = build_features(lat, lon, cfg)
    return cfg, batch, torch.from_numpy(batch.maps)


def test_straightness_keeps_the_prior_on_straight_tracks_and_stops_shuttles() -> None:
    """Straightness read from the maps equals |sum| / sum |.| of the true moves; a straight track
    keeps constant velocity, a vessel back where it started 10 h ago (a shuttle) stays put."""
    from service.core.features import decode_action

    rng = np.random.default_rng(7)
    straight = np.tile(np.array([[[6.0, 8.0]]]), (1, 10, 1))
    shuttle = np.tile(np.array([[[5.0, 2.0]], [[-5.0, -2.0]]]), (5, 1)).reshape(1, 10, 2)
    wander = rng.uniform(-20, 20, (4, 10, 2))
    moves = np.concatenate([straight, shuttle, wander])
    cfg, batch, maps = _track_features(moves)
    actor = Actor(NetworkConfig(grid_n=16, straightness_steps=10, span_km=cfg.span_km))
    expect = np.linalg.norm(moves.sum(1), axis=-1) / np.linalg.norm(moves, axis=-1).sum(1)
    got = actor.straightness(maps).detach().numpy()
    np.testing.assert_allclose(got, expect, atol=1e-3)
    with torch.no_grad():
        actor.mean_head.weight.zero_()
        actor.mean_head.bias.zero_()
        move = decode_action(batch, actor(maps).numpy(), cfg)
    np.testing.assert_allclose(move[0], moves[0, -1], atol=1e-3)  # constant velocity
    np.testing.assert_allclose(move[1], 0.0, atol=1e-3)  # stay-put
    np.testing.assert_allclose(move[2:], expect[2:, None] * moves[2:, -1], atol=1e-2)


def test_correction_scale_shrinks_only_the_learnt_correction_and_survives_a_checkpoint(
    tmp_path: Path,
) -> None:
    """lambda = 0 is the (straightness-blended) prior alone, 0.5 halves the correction, and the
    setting travels in the checkpoint's config (the buffer itself is not a weight)."""
    rng = np.random.default_rng(8)
    _, _, maps = _track_features(rng.uniform(-20, 20, (5, 10, 2)))
    actor = Actor(NetworkConfig(grid_n=16, prior_gate=True, straightness_steps=4))
    with torch.no_grad():
        actor.mean_head.weight.normal_(0.0, 0.5)
        full = actor(maps)
        prior = with_correction_scale(actor, 0.0)(maps)
        half = with_correction_scale(actor, 0.5)(maps)
    assert float((full - prior).abs().max()) > 0.1
    torch.testing.assert_close(half, 0.5 * (full + prior))
    save_actor(tmp_path / "a.pt", with_correction_scale(actor, 0.5))
    loaded, _ = load_actor(tmp_path / "a.pt")
    assert loaded.config.correction_scale == 0.5
    with torch.no_grad():
        torch.testing.assert_close(loaded(maps), half)
