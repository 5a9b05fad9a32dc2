"""The supervised CNN on the feature matrix: the paper's "CNN" baseline, delta, PPO's warm start.

The network is the CNN-PPO :class:`training.model.networks.Actor` itself (same features, same
C1/C2/F1,
same tanh-bounded head), trained by regression of its mean on the action that reproduces the true
next hourly move (:func:`service.core.features.encode_target`, a correction to the constant-velocity
prior in the motion frame). The loss is the Huber loss on the two km components (quadratic below
``huber_km``, linear above, so GPS jumps left in the tracks cannot dominate), with Adam, weight
decay and early stopping on the 1 h error of validation voyages split from the training set.

``delta_km`` (the paper's reward threshold) is this CNN's mean 1 h haversine error on the training
set. :func:`predict_positions` forecasts with it through :func:`service.core.rollout.rollout`.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from service.core.ais import HISTORY_STEPS
from service.core.features import (
    FeatureConfig,
    build_features,
    clip_norm_km,
    displacements_km,
    encode_target,
)
from service.core.geodesy import FloatArray
from service.core.rollout import rollout
from training.evaluation.scoring import TorchPolicy, one_step_errors_km
from training.model.augment import random_augment
from training.model.networks import Actor, NetworkConfig

if TYPE_CHECKING:
    from training.data.dataset import Windows

ORIGIN = HISTORY_STEPS


@dataclass
class SupervisedConfig:
    """Hyper-parameters of the supervised CNN."""

    epochs: int = 30
    """Most passes over the training windows."""
    batch_size: int = 256
    """Windows per gradient step."""
    learning_rate: float = 1e-3
    """Adam step size."""
    weight_decay: float = 1e-4
    """L2 penalty (AdamW) that keeps corrections small where the data say little."""
    huber_km: float = 5.0
    """Huber loss transition, km."""
    patience: int = 5
    """Epochs without a better validation error before stopping."""
    augment: bool = True
    """Random reflections (and rotations in the north frame) per batch."""
    max_steps_per_epoch: int | None = None
    """Cap on gradient steps per epoch (None: one pass over the windows)."""
    seed: int = 0
    """Seed of torch and of the batch order."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the training log."""
        return asdict(self)


@dataclass
class SupervisedResult:
    """What :func:`train_supervised_cnn` returns."""

    actor: Actor
    """The network with the best validation 1 h error."""
    delta_km: float
    """Mean 1 h haversine error on the training windows (the reward threshold)."""
    best_epoch: int
    """Epoch of ``actor`` (1-based)."""
    val_error_km: float
    """Its mean 1 h error on the validation windows (NaN without validation windows)."""
    train_time_s: float
    """Wall time of the fit, seconds."""
    curve: list[dict[str, float]] = field(default_factory=list)
    """Per epoch: epoch, loss, val_mean_km, wall_s."""


def training_targets(
    windows: Windows, config: FeatureConfig
) -> tuple[npt.NDArray[np.float32], FloatArray]:
    """States ``[S, C, N, N]`` and target actions ``[S, 2]`` (km) for the 1 h move of each window.

    The true move is bounded to ``max_step_km`` first, as
    :func:`service.core.features.decode_action`
    bounds every predicted move, so each target is reachable.
    """
    h = ORIGIN + 1
    batch = build_features(windows.lat[:, :h], windows.lon[:, :h], config)
    move = displacements_km(windows.lat[:, ORIGIN : h + 1], windows.lon[:, ORIGIN : h + 1])[:, 0]
    move = clip_norm_km(move, config.max_step_km)
    return batch.maps, encode_target(batch, move)


def train_supervised_cnn(
    windows: Windows,
    config: SupervisedConfig,
    *,
    feature_config: FeatureConfig,
    network_config: NetworkConfig | None = None,
    val_windows: Windows | None = None,
    log: Callable[[str], None] | None = None,
) -> SupervisedResult:
    """Fit the supervised CNN on ``windows`` (1 h targets) and measure delta on them.

    Args:
        windows: training windows (every one has at least the 1 h truth).
        config: optimisation settings.
        feature_config: how states are built (kept in the exported sidecar).
        network_config: CNN sizes; defaults to :class:`NetworkConfig` for ``feature_config``.
        val_windows: windows of held-out training voyages for early stopping (None: keep the last).
        log: where progress lines go (e.g. ``print``).
    """
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net_cfg = network_config or NetworkConfig(
        in_channels=feature_config.channels, grid_n=feature_config.grid_n
    )
    assert net_cfg.grid_n == feature_config.grid_n, "network and features disagree on grid_n"
    actor = Actor(net_cfg)
    optimizer = torch.optim.AdamW(
        actor.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    loss_fn = nn.HuberLoss(delta=config.huber_km)
    n = len(windows)
    steps = max(1, n // config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps = min(steps, config.max_steps_per_epoch)
    scale = float(net_cfg.scale_km) * 0.999

    start = time.perf_counter()
    best_state = copy.deepcopy(actor.state_dict())
    best_epoch, best_val, stale = 0, float("inf"), 0
    curve: list[dict[str, float]] = []
    for epoch in range(1, config.epochs + 1):
        actor.train()
        order = rng.permutation(n)
        losses = []
        for s in range(steps):
            idx = order[s * config.batch_size : (s + 1) * config.batch_size]
            w = windows.subset(idx)
            if config.augment:
                w = random_augment(w, feature_config, rng)
            maps, target = training_targets(w, feature_config)
            x = torch.from_numpy(maps)
            y = torch.from_numpy(np.clip(target, -scale, scale)).float()
            loss = loss_fn(actor.mean(x), y)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(actor.parameters(), 5.0)
            optimizer.step()
            losses.append(float(loss.detach()))
        val = float("nan")
        if val_windows is not None and len(val_windows) > 0:
            errs = one_step_errors_km(TorchPolicy(actor), val_windows, feature_config)
            val = float(np.mean(errs))
        wall = time.perf_counter() - start
        curve.append(
            {
                "epoch": float(epoch),
                "loss": float(np.mean(losses)),
                "val_mean_km": val,
                "wall_s": wall,
            }
        )
        improved = val_windows is None or val < best_val
        if improved:
            best_val, best_epoch, stale = val, epoch, 0
            best_state = copy.deepcopy(actor.state_dict())
        else:
            stale += 1
        if log is not None:
            rate = epoch * steps * config.batch_size / wall
            left = (config.epochs - epoch) * wall / epoch
            log(
                f"cnn epoch {epoch}/{config.epochs}  {rate:,.0f} samples/s  loss "
                f"{curve[-1]['loss']:.3f}  val 1 h {val:.3f} km (best {best_val:.3f}, epoch "
                f"{best_epoch})  <= {left:.0f} s left"
            )
        if stale >= config.patience:
            break
    actor.load_state_dict(best_state)
    actor.eval()
    train_time = time.perf_counter() - start
    delta = float(np.mean(one_step_errors_km(TorchPolicy(actor), windows, feature_config)))
    return SupervisedResult(
        actor=actor,
        delta_km=delta,
        best_epoch=best_epoch,
        val_error_km=best_val if val_windows is not None else float("nan"),
        train_time_s=train_time,
        curve=curve,
    )


def predict_positions(
    actor: Actor,
    lat_hist_deg: npt.ArrayLike,
    lon_hist_deg: npt.ArrayLike,
    feature_config: FeatureConfig,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """``[B, steps]`` autoregressive forecasts of the supervised CNN after ``[B, 11]`` windows."""
    return rollout(lat_hist_deg, lon_hist_deg, TorchPolicy(actor), feature_config, steps)
