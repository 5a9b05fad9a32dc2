"""The supervised CNN of :mod:`training.model.supervised` (owned there) as a :class:`Forecaster`.

Either loaded from a training run's checkpoint (the network that set CNN-PPO's reward delta) or
fitted here with :func:`training.model.supervised.train_supervised_cnn` (the cross-region score),
with
validation voyages split from the training windows as the training command does.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.features import FeatureConfig
from service.core.geodesy import FloatArray
from training.model.networks import Actor, NetworkConfig, load_actor
from training.model.supervised import SupervisedConfig, predict_positions, train_supervised_cnn

if TYPE_CHECKING:
    from training.data.dataset import Windows


class SupervisedCNN:
    """The paper's CNN baseline: CNN-PPO's actor network fitted by regression."""

    name = "CNN (supervised)"
    family = "neural"

    def __init__(
        self,
        feature_config: FeatureConfig,
        config: SupervisedConfig | None = None,
        *,
        val_fraction: float = 0.1,
        actor: Actor | None = None,
        network_config: NetworkConfig | None = None,
    ) -> None:
        self.feature_config = feature_config
        self.config = config or SupervisedConfig()
        self.network_config = network_config
        """CNN sizes and prior options (None: :class:`NetworkConfig` defaults for the features)."""
        self.val_fraction = val_fraction
        self.actor = actor
        self.fit_seconds = float("nan")
        """Wall time of the fit (s); NaN when loaded from a checkpoint."""
        self.info: dict[str, Any] = {}
        """Checkpoint metadata or fit summary for the report."""

    @classmethod
    def from_checkpoint(cls, path: Path, feature_config: FeatureConfig) -> SupervisedCNN:
        """The network saved by :func:`training.model.networks.save_actor` at ``path``."""
        actor, extra = load_actor(path)
        model = cls(feature_config, actor=actor)
        model.info = {"checkpoint": str(path), **extra}
        return model

    def fit(self, train: Windows) -> None:
        """Train with :func:`training.model.supervised.train_supervised_cnn` (early stopping on
        ``val_fraction`` of the training voyages)."""
        rng = np.random.default_rng(self.config.seed)
        voyages = np.unique(train.voyage_idx)
        n_val = max(1, round(self.val_fraction * len(voyages))) if len(voyages) > 1 else 0
        is_val = np.isin(train.voyage_idx, rng.choice(voyages, n_val, replace=False))
        result = train_supervised_cnn(
            train.subset(np.flatnonzero(~is_val)),
            self.config,
            feature_config=self.feature_config,
            network_config=self.network_config,
            val_windows=train.subset(np.flatnonzero(is_val)) if is_val.any() else None,
        )
        self.actor = result.actor
        self.fit_seconds = result.train_time_s
        self.info = {
            "delta_km": result.delta_km,
            "best_epoch": result.best_epoch,
            "val_error_km": result.val_error_km,
        }

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """Autoregressive forecasts through :func:`service.core.rollout.rollout`."""
        assert self.actor is not None, "fit the supervised CNN or load it from a checkpoint first"
        return predict_positions(self.actor, hist_lat_deg, hist_lon_deg, self.feature_config, steps)
