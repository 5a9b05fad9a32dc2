"""The trajectory-prediction MDP over training voyages, vectorised over many episodes at once.

One episode is a stretch of a real voyage: it starts at a random training window (10 h of history,
up to 4 h of truth after it) and steps hour by hour along the voyage.

- State: :func:`service.core.features.build_features` of the current 11-position window, ``[C, N,
N]``.
- Action: a ``[2]`` km correction (right, forward) in the window's frame, added to the feature
  prior (constant velocity) and bounded to 55.56 km by :func:`service.core.features.decode_action`.
- Transition: the window slides one hour. With ``own_predictions=True`` (the default, the
  service's autoregressive rollout) the agent's predicted position joins the window, so later steps
  see its own earlier predictions and the policy learns multi-step consistency; with ``False``
  (teacher forcing) the true position joins instead.
- Reward: the paper's ``+100`` when the haversine error of the predicted position is below
  ``delta_km`` and ``-100`` otherwise, or the distance-shaped variant the paper names as future
  work, ``100 * (1 - error / delta_km)`` clipped below at ``floor`` = -300 (equal to the binary
  reward's +-100 at 0 and 2 delta, but every kilometre counts).
- Horizon-scaled threshold (go past the paper): the paper's delta is a 1 h error, and errors grow
  with the horizon, so the k-th hour of an episode is judged against ``k * delta_km``; otherwise
  nearly every 3-4 h step would earn -100 (binary) or the floor (distance) and carry no signal.
- Termination: after ``n_future`` (<= 4) steps, when the voyage's truth runs out; the environment
  then resets that slot to a fresh random window (gymnasium's vector auto-reset), and the returned
  observation is the new episode's first state.

Windows are augmented at reset (:mod:`training.model.augment`) when ``augment`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.features import FeatureBatch, FeatureConfig, build_features, decode_action
from service.core.geodesy import FloatArray, haversine_km
from service.core.rollout import step_positions
from training.model.augment import random_augment

if TYPE_CHECKING:
    from training.data.dataset import Windows

RewardKind = Literal["binary", "distance"]


def reward_from_error(
    error_km: FloatArray, delta_km: float | FloatArray, kind: RewardKind, floor: float = -300.0
) -> FloatArray:
    """Reward per step for haversine errors ``error_km``; see the module docstring."""
    if kind == "binary":
        return np.where(error_km < delta_km, 100.0, -100.0)
    if kind == "distance":
        return np.maximum(100.0 * (1.0 - error_km / delta_km), floor)
    raise ValueError(f"unknown reward kind {kind!r}; use 'binary' or 'distance'")


@dataclass(frozen=True)
class StepResult:
    """What one vectorised step returns."""

    obs: npt.NDArray[np.float32]
    """``[E, C, N, N]`` next states (a reset slot holds its new episode's first state)."""
    reward: FloatArray
    """``[E]`` rewards of the actions just taken."""
    done: npt.NDArray[np.bool_]
    """``[E]`` True where the action ended its episode."""
    error_km: FloatArray
    """``[E]`` haversine error of each predicted position, km."""
    horizon_h: npt.NDArray[np.int64]
    """``[E]`` the forecast hour (1..4) each action predicted."""


class VoyageEnv:
    """``num_envs`` episodes over ``windows`` stepped together with numpy.

    Args:
        windows: training windows (history ``[:, :11]``, truth ``[:, 11:]``, ``n_future`` >= 1).
        config: the feature configuration (the same the exported model's sidecar will carry).
        delta_km: the reward threshold (the supervised CNN's mean 1 h training error).
        num_envs: episodes run side by side.
        reward: ``"binary"`` (the paper) or ``"distance"``.
        own_predictions: feed the agent's predictions back into its window (else teacher forcing).
        augment: reflect (and in the north frame rotate) windows at reset.
        max_steps: longest episode in hours (<= 4).
        scale_delta_by_horizon: compare the error of the k-th hour with ``k * delta_km`` (True)
            rather than ``delta_km`` at every hour.
        seed: seed of the environment's generator (window choice, augmentation).
    """

    def __init__(
        self,
        windows: Windows,
        config: FeatureConfig,
        delta_km: float,
        *,
        num_envs: int = 256,
        reward: RewardKind = "binary",
        own_predictions: bool = True,
        augment: bool = True,
        max_steps: int = MAX_HORIZON_H,
        scale_delta_by_horizon: bool = True,
        seed: int = 0,
    ) -> None:
        assert len(windows) > 0, "the environment needs at least one training window"
        assert delta_km > 0, f"delta_km must be positive, got {delta_km}"
        assert 1 <= max_steps <= MAX_HORIZON_H, f"max_steps must be 1..4, got {max_steps}"
        assert windows.lat.shape[1] == HISTORY_STEPS + 1 + MAX_HORIZON_H, (
            f"windows must hold {HISTORY_STEPS + 1 + MAX_HORIZON_H} points, got {windows.lat.shape}"
        )
        self.windows = windows
        self.config = config
        self.delta_km = float(delta_km)
        self.num_envs = num_envs
        self.reward_kind: RewardKind = reward
        self.own_predictions = own_predictions
        self.augment = augment
        self.max_steps = max_steps
        self.scale_delta_by_horizon = scale_delta_by_horizon
        self.rng = np.random.default_rng(seed)
        h = HISTORY_STEPS + 1
        self._win_lat = np.zeros((num_envs, h))
        self._win_lon = np.zeros((num_envs, h))
        self._fut_lat = np.zeros((num_envs, MAX_HORIZON_H))
        self._fut_lon = np.zeros((num_envs, MAX_HORIZON_H))
        self._n_steps = np.zeros(num_envs, np.int64)
        self._k = np.zeros(num_envs, np.int64)
        self._batch: FeatureBatch | None = None

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """``(C, N, N)`` of one state."""
        return (self.config.channels, self.config.grid_n, self.config.grid_n)

    @property
    def step_index(self) -> npt.NDArray[np.int64]:
        """``[E]`` hours already predicted in each slot's episode (0: a fresh, true history)."""
        return self._k.copy()

    def _reset_slots(self, slots: npt.NDArray[np.int64]) -> None:
        """Start fresh episodes in ``slots`` from random (augmented) training windows."""
        if slots.size == 0:
            return
        pick = self.rng.integers(0, len(self.windows), slots.size)
        w = self.windows.subset(pick)
        if self.augment:
            w = random_augment(w, self.config, self.rng)
        h = HISTORY_STEPS + 1
        self._win_lat[slots] = w.lat[:, :h]
        self._win_lon[slots] = w.lon[:, :h]
        self._fut_lat[slots] = w.lat[:, h:]
        self._fut_lon[slots] = w.lon[:, h:]
        self._n_steps[slots] = np.minimum(np.asarray(w.n_future, np.int64), self.max_steps)
        self._k[slots] = 0

    def _observe(self) -> npt.NDArray[np.float32]:
        self._batch = build_features(self._win_lat, self._win_lon, self.config)
        return self._batch.maps

    def reset(self) -> npt.NDArray[np.float32]:
        """Fresh episodes in every slot; returns ``[E, C, N, N]`` states."""
        self._reset_slots(np.arange(self.num_envs))
        return self._observe()

    def step(self, action_km: npt.ArrayLike) -> StepResult:
        """Apply ``[E, 2]`` actions (km, window frame); slide windows; auto-reset finished slots."""
        assert self._batch is not None, "call reset() before step()"
        action = np.asarray(action_km, np.float64)
        move = decode_action(self._batch, action, self.config)
        pred_lat, pred_lon = step_positions(self._win_lat[:, -1], self._win_lon[:, -1], move)
        rows = np.arange(self.num_envs)
        true_lat = self._fut_lat[rows, self._k]
        true_lon = self._fut_lon[rows, self._k]
        error = haversine_km(pred_lat, pred_lon, true_lat, true_lon)
        horizon_delta = self.delta_km * (self._k + 1 if self.scale_delta_by_horizon else 1)
        reward = reward_from_error(error, horizon_delta, self.reward_kind)
        horizon = self._k + 1
        next_lat = pred_lat if self.own_predictions else true_lat
        next_lon = pred_lon if self.own_predictions else true_lon
        self._win_lat = np.concatenate([self._win_lat[:, 1:], next_lat[:, None]], axis=1)
        self._win_lon = np.concatenate([self._win_lon[:, 1:], next_lon[:, None]], axis=1)
        self._k += 1
        done = self._k >= self._n_steps
        self._reset_slots(np.flatnonzero(done))
        obs = self._observe()
        return StepResult(obs=obs, reward=reward, done=done, error_km=error, horizon_h=horizon)
