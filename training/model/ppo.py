"""Proximal Policy Optimisation for the CNN actor-critic (Schulman et al. 2017, arXiv:1707.06347).

Laid out like cleanrl's ``ppo_continuous_action.py``: a typed hyper-parameter dataclass,
preallocated rollout buffers, an explicit reversed loop for generalised advantage estimation
(Schulman et al. 2016, arXiv:1506.02438), the clipped surrogate objective with advantage
normalisation, a value loss and an entropy bonus, global gradient-norm clipping, and seeding. The
environment and the network live in :mod:`training.model.environment` and
:mod:`training.model.networks`.

Early stopping: every ``eval_every`` updates the deterministic actor is scored by a caller-supplied
function (the mean autoregressive 1-4 h error on validation voyages, km, lower is better) and the
best actor is kept, the warm start included.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from training.model.environment import VoyageEnv
from training.model.networks import Actor, ActorCritic


@dataclass
class PPOConfig:
    """Hyper-parameters of one PPO run."""

    total_updates: int = 200
    """Policy updates (each one rollout of ``num_steps`` x ``num_envs`` transitions)."""
    num_steps: int = 8
    """Vectorised environment steps per rollout (two 4 h episodes per slot)."""
    learning_rate: float = 1e-4
    """Adam step size (small: the actor starts from the supervised CNN)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to zero over the run."""
    gamma: float = 0.95
    """Discount per hour."""
    gae_lambda: float = 0.95
    """GAE's lambda: 0 is one-step TD, 1 is Monte Carlo."""
    num_minibatches: int = 8
    """Minibatches per epoch over one rollout."""
    update_epochs: int = 4
    """Passes over each rollout."""
    clip_coef: float = 0.2
    """PPO's epsilon: the probability ratio is clipped to [1 - eps, 1 + eps]."""
    clip_vloss: bool = True
    """Clip the value update around the rollout's values as well."""
    norm_adv: bool = True
    """Normalise advantages to zero mean and unit variance per minibatch."""
    ent_coef: float = 0.0
    """Entropy bonus weight (0: the Gaussian's spread is set by the advantages alone)."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this for learning (+-100 -> +-1); logs keep the raw reward."""
    target_kl: float | None = None
    """Stop an update's epochs early when the approximate KL exceeds this (None: never)."""
    anchor_coef: float = 0.0
    """Weight of the KL divergence to the warm-start policy, KL(pi || pi_ref) =
    ||mu - mu_ref||^2 / (2 sigma^2) summed over the two components (KL-regularised RL): the
    fine-tuned actor may leave the supervised CNN only where the advantages keep paying for it."""
    anchor_first_coef: float | None = None
    """Anchor weight on the first state of each episode (a true 10 h history, where the supervised
    CNN is the 1 h regression optimum); None: ``anchor_coef`` there too. Later states hold the
    agent's own predictions, and there PPO has the most to add."""
    critic_warmup_updates: int = 0
    """First updates that fit only the value head (the warm-started actor is left as it is)."""
    max_wall_s: float | None = None
    """Safety cap on the run's wall time in seconds (None: none); the log records when it ends
    a run early, which makes that run depend on the machine's load."""
    eval_every: int = 10
    """Updates between validation scores (early stopping)."""
    seed: int = 1
    """Seed of torch's generator (sampling, minibatch order)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the training log."""
        return asdict(self)


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    next_value: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and value targets for a ``[T, E]`` rollout.

    ``dones[t]`` is 1 where the transition taken at step ``t`` ended its episode (nothing is
    bootstrapped past it); ``next_value`` ``[E]`` is the value of the state after the last step.
    Returns ``(advantages [T, E], returns [T, E])`` with ``returns = advantages + values``.
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last_gae = torch.zeros_like(next_value)
    for t in reversed(range(steps)):
        next_values = next_value if t == steps - 1 else values[t + 1]
        non_terminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * non_terminal - values[t]
        last_gae = delta + gamma * gae_lambda * non_terminal * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values


@dataclass
class LossParts:
    """The PPO loss and what went into it (for logging)."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def ppo_loss(
    new_logprob: torch.Tensor,
    old_logprob: torch.Tensor,
    advantages: torch.Tensor,
    new_value: torch.Tensor,
    old_value: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    config: PPOConfig,
) -> LossParts:
    """Clipped surrogate + value + entropy loss of one minibatch (all tensors ``[M]``)."""
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > config.clip_coef).float().mean()
    if config.norm_adv and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1 - config.clip_coef, 1 + config.clip_coef)
    policy_loss = torch.max(pg_loss1, pg_loss2).mean()
    if config.clip_vloss:
        v_unclipped = (new_value - returns) ** 2
        v_clipped = old_value + torch.clamp(
            new_value - old_value, -config.clip_coef, config.clip_coef
        )
        value_loss = 0.5 * torch.max(v_unclipped, (v_clipped - returns) ** 2).mean()
    else:
        value_loss = 0.5 * ((new_value - returns) ** 2).mean()
    entropy_mean = entropy.mean()
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    return LossParts(loss, policy_loss, value_loss, entropy_mean, approx_kl, clip_fraction)


@dataclass
class PPOResult:
    """What a PPO run returns."""

    best_actor: Actor
    """The actor with the best validation score (possibly the warm start, update 0)."""
    best_update: int
    """Update after which ``best_actor`` was taken (0: before any update)."""
    best_score_km: float
    """Its validation score (km, lower is better)."""
    final_actor: Actor
    """The actor after the last update."""
    curve: list[dict[str, float]] = field(default_factory=list)
    """Per update: update, env_steps, wall_s, mean_reward, mean_error_km, losses, log_std."""
    validation: list[dict[str, float]] = field(default_factory=list)
    """Per evaluation: update, score_km."""
    train_time_s: float = 0.0
    """Wall time of the run, seconds."""
    env_steps: int = 0
    """Transitions collected."""


def train_ppo(
    agent: ActorCritic,
    env: VoyageEnv,
    config: PPOConfig,
    *,
    score_fn: Callable[[Actor], float] | None = None,
    reference: Actor | None = None,
    log: Callable[[str], None] | None = None,
    log_every_s: float = 10.0,
) -> PPOResult:
    """Train ``agent`` on ``env`` with PPO; see the module docstring for early stopping.

    ``reference`` is the policy of the ``anchor_coef`` KL term (the warm start); it is required
    when ``anchor_coef > 0``.
    """
    assert config.anchor_coef == 0.0 or reference is not None, (
        "anchor_coef > 0 needs the reference (warm-start) actor"
    )
    torch.manual_seed(config.seed)
    optimizer = torch.optim.Adam(agent.parameters(), lr=config.learning_rate, eps=1e-5)
    n_envs, n_steps = env.num_envs, config.num_steps
    batch_size = n_envs * n_steps
    minibatch_size = batch_size // config.num_minibatches
    assert minibatch_size > 0, (
        f"num_envs x num_steps = {batch_size} is smaller than num_minibatches "
        f"= {config.num_minibatches}; use fewer minibatches"
    )
    obs_shape = env.observation_shape

    # ALGO Logic: storage setup
    obs = torch.zeros((n_steps, n_envs, *obs_shape))
    actions = torch.zeros((n_steps, n_envs, 2))
    logprobs = torch.zeros((n_steps, n_envs))
    rewards = torch.zeros((n_steps, n_envs))
    dones = torch.zeros((n_steps, n_envs))
    values = torch.zeros((n_steps, n_envs))
    ref_means = torch.zeros((n_steps, n_envs, 2))
    anchor_w = torch.zeros((n_steps, n_envs))
    if reference is not None:
        reference = copy.deepcopy(reference).eval()

    start = time.perf_counter()
    best_actor = copy.deepcopy(agent.actor)
    best_update = 0
    best_score = float("inf")
    validation: list[dict[str, float]] = []
    if score_fn is not None:
        best_score = score_fn(agent.actor)
        validation.append({"update": 0.0, "score_km": best_score})
    curve: list[dict[str, float]] = []
    next_obs = torch.from_numpy(env.reset())
    last_log = start
    env_steps = 0

    for update in range(1, config.total_updates + 1):
        if config.anneal_lr:
            frac = 1.0 - (update - 1.0) / config.total_updates
            optimizer.param_groups[0]["lr"] = frac * config.learning_rate

        # ROLLOUT: collect n_steps transitions in every environment slot
        agent.eval()
        raw_rewards = []
        errors = []
        for step in range(n_steps):
            obs[step] = next_obs
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            values[step] = value
            if reference is not None and config.anchor_coef > 0:
                with torch.no_grad():
                    ref_means[step] = reference.mean(next_obs)
                first = torch.from_numpy(env.step_index == 0)
                first_coef = (
                    config.anchor_coef
                    if config.anchor_first_coef is None
                    else config.anchor_first_coef
                )
                anchor_w[step] = torch.where(first, first_coef, config.anchor_coef)
            actions[step] = action
            logprobs[step] = logprob
            result = env.step(action.numpy())
            rewards[step] = torch.from_numpy(result.reward * config.reward_scale).float()
            dones[step] = torch.from_numpy(result.done.astype(np.float32))
            raw_rewards.append(float(result.reward.mean()))
            errors.append(float(np.nanmean(result.error_km)))
            next_obs = torch.from_numpy(result.obs)
        env_steps += batch_size

        # ADVANTAGES: reversed GAE loop
        with torch.no_grad():
            next_value = agent.get_value(next_obs)
        advantages, returns = compute_gae(
            rewards, values, dones, next_value, config.gamma, config.gae_lambda
        )

        # OPTIMISE: clipped objective over shuffled minibatches
        agent.train()
        b_obs = obs.reshape((-1, *obs_shape))
        b_actions = actions.reshape(-1, 2)
        b_logprobs = logprobs.reshape(-1)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)
        b_ref = ref_means.reshape(-1, 2)
        b_anchor_w = anchor_w.reshape(-1)
        parts: LossParts | None = None
        for _epoch in range(config.update_epochs):
            order = torch.randperm(batch_size)
            for lo in range(0, batch_size, minibatch_size):
                mb = order[lo : lo + minibatch_size]
                _, new_logprob, entropy, new_value = agent.get_action_and_value(
                    b_obs[mb], b_actions[mb]
                )
                parts = ppo_loss(
                    new_logprob,
                    b_logprobs[mb],
                    b_advantages[mb],
                    new_value,
                    b_values[mb],
                    b_returns[mb],
                    entropy,
                    config,
                )
                loss = parts.loss
                if config.anchor_coef > 0:
                    mu = agent.actor.mean(b_obs[mb])
                    var = (2.0 * agent.actor.log_std).exp()
                    kl_ref = (((mu - b_ref[mb]) ** 2) / (2.0 * var)).sum(-1)
                    loss = loss + (b_anchor_w[mb] * kl_ref).mean()
                if update <= config.critic_warmup_updates:
                    loss = config.vf_coef * parts.value_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
                optimizer.step()
            if config.target_kl is not None and float(parts.approx_kl) > config.target_kl:  # type: ignore[union-attr]
                break
        assert parts is not None

        wall = time.perf_counter() - start
        record = {
            "update": float(update),
            "env_steps": float(env_steps),
            "wall_s": wall,
            "mean_reward": float(np.mean(raw_rewards)),
            "mean_error_km": float(np.mean(errors)),
            "policy_loss": float(parts.policy_loss.detach()),
            "value_loss": float(parts.value_loss.detach()),
            "approx_kl": float(parts.approx_kl),
            "clip_fraction": float(parts.clip_fraction),
            "log_std": float(agent.actor.log_std.detach().mean()),
        }
        curve.append(record)

        if score_fn is not None and (
            update % config.eval_every == 0 or update == config.total_updates
        ):
            score = score_fn(agent.actor)
            validation.append({"update": float(update), "score_km": score})
            if score < best_score:
                best_score, best_update = score, update
                best_actor = copy.deepcopy(agent.actor)
        if score_fn is None:
            best_actor, best_update = agent.actor, update

        now = time.perf_counter()
        stop = config.max_wall_s is not None and now - start >= config.max_wall_s
        if stop and score_fn is not None and validation[-1]["update"] != update:
            score = score_fn(agent.actor)
            validation.append({"update": float(update), "score_km": score})
            if score < best_score:
                best_score, best_update = score, update
                best_actor = copy.deepcopy(agent.actor)
        if log is not None and (
            now - last_log >= log_every_s or update == config.total_updates or stop
        ):
            last_log = now
            rate = env_steps / wall
            left = (config.total_updates - update) * wall / update
            log(
                f"ppo update {update}/{config.total_updates}  {rate:,.0f} samples/s  "
                f"mean reward {record['mean_reward']:+.1f}  mean error "
                f"{record['mean_error_km']:.2f} km  best val {best_score:.3f} km "
                f"(update {best_update})  {left:.0f} s left"
            )
        if stop:
            if log is not None:
                log(f"ppo: wall-time cap {config.max_wall_s} s reached after update {update}")
            break

    return PPOResult(
        best_actor=copy.deepcopy(best_actor),
        best_update=best_update,
        best_score_km=best_score,
        final_actor=agent.actor,
        curve=curve,
        validation=validation,
        train_time_s=time.perf_counter() - start,
        env_steps=env_steps,
    )
