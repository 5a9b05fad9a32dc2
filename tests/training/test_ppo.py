"""PPO: GAE against hand-computed cases, properties of the clipped loss, a seeded real run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.core.features import FeatureConfig
from tests.training.cnn_ppo_data import build_dataset
from training.data.dataset import Dataset
from training.model.environment import VoyageEnv
from training.model.networks import ActorCritic, NetworkConfig
from training.model.ppo import PPOConfig, compute_gae, ppo_loss, train_ppo

torch.set_num_threads(1)


def test_gae_matches_hand_computation() -> None:
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [0.0], [1.0]])
    adv, ret = compute_gae(rewards, values, dones, torch.tensor([10.0]), gamma=0.9, gae_lambda=0.8)
    # t=2 ends the episode: delta = 3 - 1.5; t=1: 2 + 0.9*1.5 - 1 = 2.35, A = 2.35 + 0.72*1.5;
    # t=0: 1 + 0.9*1.0 - 0.5 = 1.4, A = 1.4 + 0.72*3.43.
    expected = torch.tensor([[1.4 + 0.72 * 3.43], [3.43], [1.5]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_gae_bootstraps_only_across_non_terminal_steps() -> None:
    rewards = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    values = torch.zeros(2, 2)
    dones = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    adv, _ = compute_gae(
        rewards, values, dones, torch.tensor([2.0, 2.0]), gamma=0.5, gae_lambda=1.0
    )
    # env 0: the first transition ends an episode, so nothing flows back into it.
    torch.testing.assert_close(adv[:, 0], torch.tensor([1.0, 2.0]))
    # env 1: 1 + 0.5 * (1 + 0.5 * 2) = 2 at t=0, 1 + 0.5 * 2 = 2 at t=1.
    torch.testing.assert_close(adv[:, 1], torch.tensor([2.0, 2.0]))


def test_gae_with_lambda_one_is_the_discounted_return_minus_value() -> None:
    rng = np.random.default_rng(0)
    r = torch.tensor(rng.normal(size=(6, 1)), dtype=torch.float32)
    v = torch.tensor(rng.normal(size=(6, 1)), dtype=torch.float32)
    d = torch.zeros(6, 1)
    _, ret = compute_gae(r, v, d, torch.tensor([0.7]), gamma=0.9, gae_lambda=1.0)
    mc = [0.0] * 6
    acc = 0.7
    for t in reversed(range(6)):
        acc = float(r[t, 0]) + 0.9 * acc
        mc[t] = acc
    torch.testing.assert_close(ret[:, 0], torch.tensor(mc))


def _loss_parts(ratio: torch.Tensor, adv: torch.Tensor, cfg: PPOConfig):  # type: ignore[no-untyped-def]
    new_lp = torch.log(ratio).clone().requires_grad_(True)
    zeros = torch.zeros_like(ratio)
    parts = ppo_loss(new_lp, zeros, adv, zeros, zeros, zeros, zeros, cfg)
    parts.policy_loss.backward()
    return parts, new_lp.grad


def test_clipped_objective_stops_the_gradient_outside_the_trust_region() -> None:
    cfg = PPOConfig(clip_coef=0.2, norm_adv=False)
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.9, 1.5, 0.5])
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0, -1.0, 1.0])
    _, grad = _loss_parts(ratio, adv, cfg)
    assert grad is not None
    # Ratio above 1 + eps with a positive advantage, or below 1 - eps with a negative one: no push.
    assert grad[0] == 0 and grad[1] == 0
    # Inside the region, or where the move would be undone (pessimistic side): gradient flows.
    assert torch.all(grad[2:] != 0)


def test_clipped_objective_is_a_pessimistic_bound_and_exact_at_ratio_one() -> None:
    cfg = PPOConfig(clip_coef=0.2, norm_adv=False)
    rng = np.random.default_rng(1)
    ratio = torch.tensor(np.exp(rng.normal(0, 0.5, 256)), dtype=torch.float32)
    adv = torch.tensor(rng.normal(size=256), dtype=torch.float32)
    parts, _ = _loss_parts(ratio, adv, cfg)
    assert float(parts.policy_loss.detach()) >= float(-(adv * ratio).mean()) - 1e-6
    ones, _ = _loss_parts(torch.ones(256), adv, cfg)
    torch.testing.assert_close(ones.policy_loss.detach(), -adv.mean())
    assert float(ones.approx_kl) == pytest.approx(0.0, abs=1e-7)
    assert float(ones.clip_fraction) == 0.0


def test_advantage_normalisation_makes_the_loss_scale_free() -> None:
    cfg = PPOConfig(norm_adv=True)
    ratio = torch.tensor([1.1, 0.95, 1.0, 1.3])
    adv = torch.tensor([1.0, -2.0, 0.5, 3.0])
    a, _ = _loss_parts(ratio, adv, cfg)
    b, _ = _loss_parts(ratio, adv * 100 + 7, cfg)
    torch.testing.assert_close(a.policy_loss.detach(), b.policy_loss.detach())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return build_dataset(tmp_path_factory.mktemp("ppo"))


def _run(ds: Dataset, seed: int) -> list[dict[str, float]]:
    cfg = FeatureConfig(grid_n=16)
    agent = ActorCritic(NetworkConfig(grid_n=16, c1_channels=4, c2_channels=8, hidden=16))
    env = VoyageEnv(ds.train, cfg, delta_km=3.0, num_envs=16, seed=seed)
    ppo = PPOConfig(total_updates=3, num_steps=4, num_minibatches=2, update_epochs=2, seed=seed)
    torch.manual_seed(seed)
    agent = ActorCritic(NetworkConfig(grid_n=16, c1_channels=4, c2_channels=8, hidden=16))
    result = train_ppo(agent, env, ppo)
    assert result.env_steps == 3 * 4 * 16
    assert len(result.curve) == 3
    return result.curve


def test_ppo_runs_on_real_voyages_and_is_reproducible_from_its_seed(dataset: Dataset) -> None:
    a = _run(dataset, seed=3)
    b = _run(dataset, seed=3)
    c = _run(dataset, seed=4)
    keys = ("mean_reward", "mean_error_km", "policy_loss", "value_loss")
    assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]
    assert [r["mean_error_km"] for r in a] != [r["mean_error_km"] for r in c]
    for r in a:
        assert np.isfinite([r[k] for k in keys]).all()
        assert -100.0 <= r["mean_reward"] <= 100.0
