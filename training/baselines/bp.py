"""BP: a back-propagation network (multi-layer perceptron) on the flattened feature matrix."""

from __future__ import annotations

import torch
from torch import nn

from service.core.features import FeatureConfig
from training.baselines.neural import NeuralForecaster, NeuralTrainConfig


class BPNet(nn.Module):
    """``[B, C, N, N]`` maps -> two ReLU hidden layers -> ``[B, 2]`` scaled action."""

    def __init__(self, config: FeatureConfig, hidden: tuple[int, int] = (256, 64)) -> None:
        super().__init__()
        inputs = config.channels * config.grid_n * config.grid_n
        self.net = nn.Sequential(
            nn.Flatten(),
            nn.Linear(inputs, hidden[0]),
            nn.ReLU(),
            nn.Linear(hidden[0], hidden[1]),
            nn.ReLU(),
            nn.Linear(hidden[1], 2),
        )

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """Scaled action for each state."""
        out: torch.Tensor = self.net(maps)
        return out


def make_bp(config: FeatureConfig, train: NeuralTrainConfig | None = None) -> NeuralForecaster:
    """The BP baseline on feature configuration ``config``."""
    return NeuralForecaster("BP", BPNet, "maps", config, train)
