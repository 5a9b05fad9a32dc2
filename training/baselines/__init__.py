"""Every baseline the evaluation sets CNN-PPO against, behind one interface (:class:`Forecaster`).

- kinematic (:mod:`~training.baselines.kinematic`): stay-put, constant velocity, dead reckoning;
- statistical: constant-velocity Kalman filter (:mod:`~training.baselines.kalman`), polynomial
  fitting extrapolation (:mod:`~training.baselines.polynomial`), grey GM(1,1) after spline
  interpolation (:mod:`~training.baselines.grey`), each tuned on the training windows;
- neural, one-step and rolled out autoregressively on the same features and targets as CNN-PPO:
  BP (:mod:`~training.baselines.bp`), LSTM (:mod:`~training.baselines.lstm`), GCN
  (:mod:`~training.baselines.gcn`), Transformer (:mod:`~training.baselines.transformer`).

The supervised CNN comes from :mod:`training.model.supervised` (it also sets CNN-PPO's reward
delta).
"""

from __future__ import annotations

from service.core.features import FeatureConfig
from training.baselines.base import Forecaster
from training.baselines.bp import make_bp
from training.baselines.gcn import make_gcn
from training.baselines.grey import GreyGM11
from training.baselines.kalman import KalmanCV
from training.baselines.kinematic import ConstantVelocity, DeadReckoning, StayPut
from training.baselines.lstm import make_lstm
from training.baselines.neural import NeuralForecaster, NeuralTrainConfig
from training.baselines.polynomial import PolynomialExtrapolation
from training.baselines.transformer import make_transformer


def classical_baselines() -> list[Forecaster]:
    """Kinematic and statistical baselines, cheapest first."""
    return [
        StayPut(),
        ConstantVelocity(),
        DeadReckoning(),
        KalmanCV(),
        PolynomialExtrapolation(),
        GreyGM11(),
    ]


def neural_baselines(
    config: FeatureConfig, train: NeuralTrainConfig | None = None
) -> list[NeuralForecaster]:
    """The paper's learnt baselines (supervised CNN aside) on feature configuration ``config``."""
    return [make(config, train) for make in (make_bp, make_lstm, make_gcn, make_transformer)]


__all__ = [
    "ConstantVelocity",
    "DeadReckoning",
    "Forecaster",
    "GreyGM11",
    "KalmanCV",
    "NeuralForecaster",
    "NeuralTrainConfig",
    "PolynomialExtrapolation",
    "StayPut",
    "classical_baselines",
    "neural_baselines",
]
