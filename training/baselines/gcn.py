"""GCN on the temporal chain graph (Kipf & Welling 2017).

Nodes are the window's hourly moves in time order, each joined to its predecessor and successor;
two graph convolutions ``H' = ReLU(D^-1/2 (A + I) D^-1/2 H W)`` mix neighbouring hours and the
last node (the latest move) is read out.
"""

from __future__ import annotations

import torch
from torch import nn

from service.core.features import FeatureConfig
from training.baselines.neural import SEQUENCE_FEATURES, NeuralForecaster, NeuralTrainConfig


def chain_adjacency(nodes: int) -> torch.Tensor:
    """Symmetric-normalised adjacency with self-loops ``D^-1/2 (A + I) D^-1/2`` of a chain."""
    a = torch.eye(nodes)
    idx = torch.arange(nodes - 1)
    a[idx, idx + 1] = 1.0
    a[idx + 1, idx] = 1.0
    d_inv_sqrt = a.sum(dim=1).rsqrt()
    return d_inv_sqrt[:, None] * a * d_inv_sqrt[None, :]


class GraphConv(nn.Module):
    """One graph convolution ``A_hat H W + b`` with a fixed normalised adjacency."""

    def __init__(self, adjacency: torch.Tensor, inputs: int, outputs: int) -> None:
        super().__init__()
        self.register_buffer("adjacency", adjacency)
        self.linear = nn.Linear(inputs, outputs)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """``[B, nodes, inputs]`` -> ``[B, nodes, outputs]``."""
        adjacency: torch.Tensor = self.adjacency
        out: torch.Tensor = self.linear(torch.matmul(adjacency, h))
        return out


class GCNNet(nn.Module):
    """Two ReLU graph convolutions on the chain of hourly moves, last-node readout."""

    def __init__(self, config: FeatureConfig, hidden: int = 64) -> None:
        super().__init__()
        adjacency = chain_adjacency(config.history_steps)
        self.conv1 = GraphConv(adjacency, SEQUENCE_FEATURES, hidden)
        self.conv2 = GraphConv(adjacency, hidden, hidden)
        self.head = nn.Linear(hidden, 2)

    def forward(self, seq: torch.Tensor) -> torch.Tensor:
        """Scaled action for each ``[B, nodes, 4]`` graph signal."""
        h = torch.relu(self.conv1(seq))
        h = torch.relu(self.conv2(h))
        out: torch.Tensor = self.head(h[:, -1, :])
        return out


def make_gcn(config: FeatureConfig, train: NeuralTrainConfig | None = None) -> NeuralForecaster:
    """The GCN baseline on feature configuration ``config``."""
    return NeuralForecaster("GCN", GCNNet, "sequence", config, train)
