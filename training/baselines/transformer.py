"""Transformer encoder on the window's hourly sequence (Vaswani et al. 2017).

A linear embedding plus a learnt position embedding, two pre-norm encoder layers with multi-head
self-attention, and the last token (the latest move) read out.
"""

from __future__ import annotations

import torch
from torch import nn

from service.core.features import FeatureConfig
from training.baselines.neural import SEQUENCE_FEATURES, NeuralForecaster, NeuralTrainConfig


class TransformerNet(nn.Module):
    """``[B, T, 4]`` -> 2-layer encoder (4 heads) -> last token -> ``[B, 2]`` scaled action."""

    def __init__(
        self, config: FeatureConfig, d_model: int = 32, heads: int = 4, layers: int = 2
    ) -> None:
        super().__init__()
        self.embed = nn.Linear(SEQUENCE_FEATURES, d_model)
        self.position = nn.Parameter(torch.zeros(1, config.history_steps, d_model))
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d_model,
            heads,
            dim_feedforward=2 * d_model,
            dropout=0.0,
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d_model, 2)

    def forward(self, seq: torch.Tensor) -> torch.Tensor:
        """Scaled action for each sequence."""
        h = self.encoder(self.embed(seq) + self.position)
        out: torch.Tensor = self.head(h[:, -1, :])
        return out


def make_transformer(
    config: FeatureConfig, train: NeuralTrainConfig | None = None
) -> NeuralForecaster:
    """The Transformer baseline on feature configuration ``config``."""
    return NeuralForecaster("Transformer", TransformerNet, "sequence", config, train)
