"""Shared training and autoregressive forecasting for the learnt one-step baselines.

Every neural baseline (BP, LSTM, GCN, Transformer) learns the same thing as the supervised CNN and
CNN-PPO: from a window's state, the action (km, window frame, a correction to the feature
configuration's prior) that reaches the next hourly position, built with
:func:`service.core.features.encode_target`. Two input kinds exist:

- ``"maps"``: the feature matrix ``[B, C, N, N]`` itself
(:func:`service.core.features.build_features`);
  forecasts go through :func:`service.core.rollout.rollout`, the loop the service uses;
- ``"sequence"``: the ten hourly displacements and positions of the window, in the same frame as
  the maps, as a ``[B, 10, 4]`` sequence (right/forward displacement and position relative to the
  origin, scaled by the raster half-width); forecasts go through :func:`sequence_rollout`, the
  same loop with the sequence in place of the rasters.

Training: Adam on the mean squared action error (actions scaled by their training RMS), a
voyage-level validation split of the training windows for early stopping (the best epoch's
weights are kept), an epoch and wall-clock budget, and a fixed seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from service.core.features import (
    FeatureBatch,
    FeatureConfig,
    displacements_km,
    features_from_displacements,
    to_frame,
)
from service.core.geodesy import FloatArray
from service.core.rollout import rollout, rollout_actor
from training.baselines.base import one_step_targets

if TYPE_CHECKING:
    from training.data.dataset import Windows

InputKind = Literal["maps", "sequence"]

#: Features per node of a ``"sequence"`` input.
SEQUENCE_FEATURES = 4


@dataclass(frozen=True)
class NeuralTrainConfig:
    """Hyper-parameters of a neural baseline's supervised fit."""

    max_epochs: int = 40
    """Passes over the training windows at most."""
    max_seconds: float = 150.0
    """Wall-clock budget of one fit (s); training stops after the epoch that crosses it."""
    batch_size: int = 256
    """Windows per gradient step."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-5
    """Adam L2 penalty."""
    patience: int = 5
    """Epochs without a better validation loss before stopping."""
    val_fraction: float = 0.1
    """Share of training voyages held out for early stopping."""
    seed: int = 0
    """Seed of the initial weights, the split and the batch order."""


@dataclass
class FitLog:
    """What one fit did: the numbers behind the training-time figure."""

    seconds: float = 0.0
    """Wall-clock time of the fit (s), input preparation included."""
    epochs: int = 0
    """Epochs run."""
    best_epoch: int = 0
    """Epoch whose weights were kept (1-based)."""
    train_loss: list[float] = field(default_factory=list)
    """Mean training loss per epoch (scaled action MSE)."""
    val_loss: list[float] = field(default_factory=list)
    """Validation loss per epoch."""
    n_train: int = 0
    """Training windows used for gradient steps."""
    n_val: int = 0
    """Validation windows."""
    parameters: int = 0
    """Trainable parameters."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def sequence_inputs(
    disp_en_km: npt.NDArray[np.float64], heading: npt.NDArray[np.float64], scale_km: float
) -> npt.NDArray[np.float32]:
    """``[B, S, 4]`` sequence of (right, forward) displacement and position relative to the
    origin, both in the window frame given by ``heading`` ``[B, 2]`` and divided by
    ``scale_km``."""
    disp_rf = to_frame(disp_en_km, heading)
    # Position of the start of each hourly move relative to the origin (the last point).
    pos_rf = -np.cumsum(disp_rf[:, ::-1, :], axis=1)[:, ::-1, :]
    return np.concatenate([disp_rf, pos_rf / 10.0], axis=-1).astype(np.float32) / np.float32(
        scale_km
    )


class NeuralForecaster:
    """A torch module trained as a one-step policy and rolled out autoregressively."""

    family = "neural"

    def __init__(
        self,
        name: str,
        make_module: Callable[[FeatureConfig], nn.Module],
        input_kind: InputKind,
        feature_config: FeatureConfig,
        train_config: NeuralTrainConfig | None = None,
    ) -> None:
        self.name = name
        self.input_kind: InputKind = input_kind
        self.feature_config = feature_config
        self.train_config = train_config or NeuralTrainConfig()
        torch.manual_seed(self.train_config.seed)
        self.module = make_module(feature_config)
        self.action_scale_km = 1.0
        """Training RMS of one action component (km): the network's output unit."""
        self.log = FitLog(parameters=sum(p.numel() for p in self.module.parameters()))

    # -- inputs ---------------------------------------------------------------------------------
    def _inputs(self, disp_en: npt.NDArray[np.float64]) -> torch.Tensor:
        batch = features_from_displacements(disp_en, self.feature_config)
        return self._inputs_from(batch, disp_en)

    def _inputs_from(self, batch: FeatureBatch, disp_en: npt.NDArray[np.float64]) -> torch.Tensor:
        if self.input_kind == "maps":
            return torch.from_numpy(batch.maps)
        return torch.from_numpy(
            sequence_inputs(disp_en, batch.heading, self.feature_config.span_km)
        )

    def _act(self, inputs: torch.Tensor) -> npt.NDArray[np.float64]:
        self.module.eval()
        with torch.no_grad():
            out = self.module(inputs)
        return np.asarray(out.numpy(), np.float64) * self.action_scale_km

    # -- fitting --------------------------------------------------------------------------------
    def fit(self, train: Windows) -> None:
        """Supervised fit on the one-step targets of ``train`` (see the module docstring)."""
        cfg = self.train_config
        start = time.perf_counter()
        rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)
        disp_en, target = one_step_targets(train, self.feature_config)
        voyages = np.unique(train.voyage_idx)
        n_val_voyages = max(1, round(cfg.val_fraction * len(voyages))) if len(voyages) > 1 else 0
        val_voyages = rng.choice(voyages, n_val_voyages, replace=False)
        is_val = np.isin(train.voyage_idx, val_voyages)
        tr, va = np.flatnonzero(~is_val), np.flatnonzero(is_val)
        assert len(tr) > 0, "no training windows left after the validation split"
        self.action_scale_km = float(np.sqrt(np.mean(target[tr] ** 2))) or 1.0
        y = torch.from_numpy((target / self.action_scale_km).astype(np.float32))
        opt = torch.optim.Adam(self.module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        best_loss, best_state, stale = float("inf"), None, 0
        self.log = FitLog(
            n_train=len(tr),
            n_val=len(va),
            parameters=sum(p.numel() for p in self.module.parameters()),
        )
        for epoch in range(1, cfg.max_epochs + 1):
            self.module.train()
            order = rng.permutation(tr)
            total = 0.0
            for lo in range(0, len(order), cfg.batch_size):
                idx = order[lo : lo + cfg.batch_size]
                loss = nn.functional.mse_loss(self.module(self._inputs(disp_en[idx])), y[idx])
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
                opt.step()
                total += float(loss.detach()) * len(idx)
            self.log.train_loss.append(total / len(tr))
            val_loss = self._loss(disp_en[va], y[va]) if len(va) else self.log.train_loss[-1]
            self.log.val_loss.append(val_loss)
            self.log.epochs = epoch
            if val_loss < best_loss:
                best_loss, stale, self.log.best_epoch = val_loss, 0, epoch
                best_state = {k: v.detach().clone() for k, v in self.module.state_dict().items()}
            else:
                stale += 1
            if stale >= cfg.patience or time.perf_counter() - start > cfg.max_seconds:
                break
        if best_state is not None:
            self.module.load_state_dict(best_state)
        self.log.seconds = time.perf_counter() - start

    def _loss(self, disp_en: npt.NDArray[np.float64], y: torch.Tensor, chunk: int = 1024) -> float:
        self.module.eval()
        total = 0.0
        with torch.no_grad():
            for lo in range(0, len(y), chunk):
                out = self.module(self._inputs(disp_en[lo : lo + chunk]))
                total += float(nn.functional.mse_loss(out, y[lo : lo + chunk], reduction="sum"))
        return total / (len(y) * 2)

    # -- forecasting ----------------------------------------------------------------------------
    def policy(self, maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """The fitted network as a :data:`service.core.rollout.Policy` (``"maps"`` input only)."""
        assert self.input_kind == "maps", f"{self.name} takes sequences, not feature maps"
        return self._act(torch.from_numpy(np.ascontiguousarray(maps, np.float32)))

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
        chunk: int = 1024,
    ) -> tuple[FloatArray, FloatArray]:
        """Autoregressive ``steps``-hour forecasts, ``chunk`` windows per network call."""
        out_lat = np.empty((len(hist_lat_deg), steps))
        out_lon = np.empty((len(hist_lat_deg), steps))
        for lo in range(0, len(hist_lat_deg), chunk):
            la, lo_ = hist_lat_deg[lo : lo + chunk], hist_lon_deg[lo : lo + chunk]
            if self.input_kind == "maps":
                pla, plo = rollout(la, lo_, self.policy, self.feature_config, steps)
            else:
                pla, plo = sequence_rollout(la, lo_, self, steps)
            out_lat[lo : lo + chunk], out_lon[lo : lo + chunk] = pla, plo
        return out_lat, out_lon


def sequence_rollout(
    lat_hist_deg: FloatArray, lon_hist_deg: FloatArray, model: NeuralForecaster, steps: int
) -> tuple[FloatArray, FloatArray]:
    """:func:`service.core.rollout.rollout` for a ``"sequence"`` network: the same sliding window,
    prior and action decoding, with the sequence input in place of the rasters."""

    def act(batch: FeatureBatch, lat: FloatArray, lon: FloatArray) -> npt.NDArray[np.float64]:
        return model._act(model._inputs_from(batch, displacements_km(lat, lon)))

    return rollout_actor(lat_hist_deg, lon_hist_deg, act, model.feature_config, steps)
