"""LSTM on positions: the window's hourly positions and moves as a sequence, last hidden state
read out (see :func:`training.baselines.neural.sequence_inputs` for the inputs)."""

from __future__ import annotations

import torch
from torch import nn

from service.core.features import FeatureConfig
from training.baselines.neural import SEQUENCE_FEATURES, NeuralForecaster, NeuralTrainConfig


class LSTMNet(nn.Module):
    """``[B, T, 4]`` -> one-layer LSTM -> last hidden state -> ``[B, 2]`` scaled action."""

    def __init__(self, config: FeatureConfig, hidden: int = 64) -> None:
        super().__init__()
        self.lstm = nn.LSTM(SEQUENCE_FEATURES, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 2)

    def forward(self, seq: torch.Tensor) -> torch.Tensor:
        """Scaled action for each sequence."""
        _, (h_n, _) = self.lstm(seq)
        out: torch.Tensor = self.head(h_n[-1])
        return out


def make_lstm(config: FeatureConfig, train: NeuralTrainConfig | None = None) -> NeuralForecaster:
    """The LSTM baseline on feature configuration ``config``."""
    return NeuralForecaster("LSTM", LSTMNet, "sequence", config, train)
