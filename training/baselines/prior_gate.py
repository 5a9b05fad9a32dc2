"""The prior gate (issue 8): a 13-input gate that blends constant velocity, dead reckoning from
the current velocity and stay-put, per horizon; the floor a learnt model must clear.

Inputs are :func:`service.core.priors.gate_features` (two speeds, 3 h and 10 h straightness and
the back-test errors of the three priors started 1, 2 and 3 h before the origin), standardised;
one hidden layer of 32 tanh units; per horizon a softmax over the three priors, whose positions
(in the frame tangent at the origin) it averages with those weights. It is fitted by Adam on the
mean over horizons of each horizon's squared error divided by the best single prior's mean squared
error there (so every horizon counts alike), with early stopping on a voyage-level validation
part of the training samples (never the test split). Forecasting is numpy only.

The gate needs more than the hourly history: the lead positions of
:func:`service.core.priors.lead_times_s`, carried by
:class:`training.evaluation.comparison.SampleSet`.
Such forecasters say so with ``uses_leads = True`` and implement :meth:`fit_samples` and
:meth:`predict_samples`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from service.core.geodesy import FloatArray, from_local_km
from service.core.priors import (
    N_GATE_FEATURES,
    PRIORS,
    current_velocity,
    fix_velocity,
    gate_features,
    local_km,
    prior_forecasts,
)

if TYPE_CHECKING:
    from training.data.dataset import Windows
    from training.evaluation.comparison import SampleSet


@dataclass(frozen=True)
class PriorGateConfig:
    """Fitting settings of :class:`PriorGate`."""

    hidden: int = 32
    steps: int = 4
    """Horizons the gate has a softmax for (1..steps h)."""
    epochs: int = 800
    learning_rate: float = 1e-2
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    """Share of the training voyages held out for early stopping."""
    patience: int = 250
    """Epochs without a better validation loss before stopping (the loss has long plateaus:
    60 stopped near the uniform blend on the leave-one-region-out rotations)."""
    seed: int = 0
    use_reported_course: bool = False
    """Dead reckoning from the reported SOG/COG where present (else the fixes' velocity)."""


@dataclass
class PriorGateLog:
    """What the fit did."""

    seconds: float = 0.0
    n_fit: int = 0
    n_val: int = 0
    best_epoch: int = 0
    val_rmse_km: list[float] = field(default_factory=list)
    """Per horizon, the best epoch's validation RMSE (km)."""
    val_best_prior_rmse_km: list[float] = field(default_factory=list)
    """Per horizon, the best single prior's validation RMSE (km)."""
    mean_weights: list[list[float]] = field(default_factory=list)
    """Per horizon, the mean softmax weight of each prior on the validation samples."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def _velocity(samples: SampleSet, reported: bool) -> tuple[FloatArray, FloatArray]:
    assert samples.lead_lat is not None and samples.lead_lon is not None, (
        f"sample set {samples.name!r} has no lead positions; the prior gate needs them"
    )
    lat, lon = samples.hist_lat[:, -1], samples.hist_lon[:, -1]
    if reported:
        return current_velocity(
            lat,
            lon,
            samples.lead_lat[:, 0],
            samples.lead_lon[:, 0],
            samples.sog_kn,
            samples.cog_deg,
        )
    return fix_velocity(lat, lon, samples.lead_lat[:, 0], samples.lead_lon[:, 0])


def prior_positions_km(samples: SampleSet, steps: int, reported: bool = False) -> FloatArray:
    """``[S, 3, steps, 2]`` (east, north) km of the three priors in the frame at each origin."""
    speed, course = _velocity(samples, reported)
    p_lat, p_lon = prior_forecasts(samples.hist_lat, samples.hist_lon, speed, course, steps)
    return local_km(samples.hist_lat[:, -1], samples.hist_lon[:, -1], p_lat, p_lon)


class PriorGate:
    """Per-horizon softmax blend of the three kinematic priors from 13 scalars.

    A variant with other priors or inputs (``benchmarks/bench_gate_variants.py``) overrides
    :attr:`n_priors` / :meth:`prior_positions` and :attr:`n_features` / :meth:`features`.
    """

    name = "prior gate"
    family = "neural"
    uses_leads = True
    n_features: int = N_GATE_FEATURES
    """Columns of :meth:`features`."""
    n_priors: int = len(PRIORS)
    """Priors of :meth:`prior_positions`."""

    def __init__(self, config: PriorGateConfig | None = None, name: str | None = None) -> None:
        self.config = config or PriorGateConfig()
        if name is not None:
            self.name = name
        self.mean = np.zeros(self.n_features)
        self.std = np.ones(self.n_features)
        rng = np.random.default_rng(self.config.seed)
        h, k = self.config.hidden, self.config.steps * self.n_priors
        self.w1 = rng.normal(0, 1 / np.sqrt(self.n_features), (self.n_features, h))
        self.b1 = np.zeros(h)
        self.w2 = np.zeros((h, k))
        self.b2 = np.zeros(k)
        self.log = PriorGateLog()
        self.info: dict[str, Any] = {"config": asdict(self.config)}

    # -- numpy forward ----------------------------------------------------------------------
    def weights(self, features: npt.ArrayLike) -> FloatArray:
        """``[S, steps, 3]`` softmax weights of the priors."""
        x = (np.asarray(features, np.float64) - self.mean) / self.std
        logits = np.tanh(x @ self.w1 + self.b1) @ self.w2 + self.b2
        logits = logits.reshape(len(x), self.config.steps, self.n_priors)
        logits -= logits.max(axis=-1, keepdims=True)
        e = np.exp(logits)
        return np.asarray(e / e.sum(axis=-1, keepdims=True), np.float64)

    def prior_positions(self, samples: SampleSet, steps: int) -> FloatArray:
        """``[S, n_priors, steps, 2]`` (east, north) km of the priors at each origin
        (:func:`prior_positions_km`)."""
        return prior_positions_km(samples, steps, self.config.use_reported_course)

    def features(self, samples: SampleSet) -> FloatArray:
        """:func:`service.core.priors.gate_features` of the samples."""
        assert samples.lead_lat is not None and samples.lead_lon is not None
        return gate_features(samples.hist_lat, samples.hist_lon, samples.lead_lat, samples.lead_lon)

    # -- Forecaster -------------------------------------------------------------------------
    def fit(self, train: Windows) -> None:
        """The gate needs lead positions: use :meth:`fit_samples`."""
        raise TypeError("PriorGate is fitted on a SampleSet with lead positions (fit_samples)")

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The gate needs lead positions: use :meth:`predict_samples`."""
        raise TypeError("PriorGate forecasts a SampleSet with lead positions (predict_samples)")

    def predict_samples(self, samples: SampleSet, steps: int) -> tuple[FloatArray, FloatArray]:
        """``(lat, lon)`` ``[S, steps]`` of the blended priors."""
        assert steps <= self.config.steps, f"the gate has {self.config.steps} horizons"
        priors = self.prior_positions(samples, steps)
        w = self.weights(self.features(samples))[:, :steps, :]
        blend = np.einsum("shp,sphc->shc", w, priors)
        lat0 = np.repeat(samples.hist_lat[:, -1:], steps, axis=1)
        lon0 = np.repeat(samples.hist_lon[:, -1:], steps, axis=1)
        return from_local_km(lat0, lon0, blend[..., 0], blend[..., 1])

    def fit_samples(self, train: SampleSet) -> None:
        """Fit on training samples (all ``steps`` future hours known), early stopping on a
        voyage-level validation part of them."""
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # tiny full-batch steps: more threads only add overhead
        try:
            self._fit(train, torch)
        finally:
            torch.set_num_threads(threads)

    def _fit(self, train: SampleSet, torch: Any) -> None:
        cfg = self.config
        start = time.perf_counter()
        assert train.steps >= cfg.steps, "training samples need every horizon of the gate"
        feats = self.features(train)
        priors = self.prior_positions(train, cfg.steps)
        truth = local_km(
            train.hist_lat[:, -1],
            train.hist_lon[:, -1],
            train.true_lat[:, : cfg.steps],
            train.true_lon[:, : cfg.steps],
        )
        rng = np.random.default_rng(cfg.seed)
        voyages = np.unique(train.groups)
        n_val = max(1, round(cfg.val_fraction * len(voyages))) if len(voyages) > 1 else 0
        val_voy = rng.choice(voyages, n_val, replace=False) if n_val else np.array([], np.int64)
        is_val = np.isin(train.groups, val_voy)
        if not is_val.any() or is_val.all():
            is_val = np.zeros(len(train), np.bool_)
            is_val[rng.choice(len(train), max(1, len(train) // 5), replace=False)] = True
        fit_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
        self.mean = feats[fit_idx].mean(axis=0)
        self.std = feats[fit_idx].std(axis=0) + 1e-6
        x = torch.tensor((feats - self.mean) / self.std, dtype=torch.float32)
        p = torch.tensor(priors, dtype=torch.float32)
        y = torch.tensor(truth, dtype=torch.float32)
        prior_mse = ((p - y[:, None]) ** 2).sum(-1).mean(0)  # [n_priors, steps]
        scale = prior_mse[:, :].min(dim=0).values.clamp_min(1e-6)  # [steps]

        torch.manual_seed(cfg.seed)
        hidden = torch.nn.Linear(self.n_features, cfg.hidden)
        head = torch.nn.Linear(cfg.hidden, cfg.steps * self.n_priors)
        net = torch.nn.Sequential(hidden, torch.nn.Tanh(), head)
        torch.nn.init.zeros_(head.weight)
        torch.nn.init.zeros_(head.bias)
        opt = torch.optim.Adam(
            net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay
        )

        def sq_err(idx: torch.Tensor) -> torch.Tensor:
            logits = net(x[idx]).reshape(len(idx), cfg.steps, self.n_priors)
            w = torch.softmax(logits, dim=-1)
            blend = torch.einsum("shp,sphc->shc", w, p[idx])
            return ((blend - y[idx]) ** 2).sum(-1)  # [n, steps]

        fit_t = torch.as_tensor(fit_idx)
        val_t = torch.as_tensor(val_idx)
        best = (float("inf"), 0, [s.detach().clone() for s in net.state_dict().values()])
        for epoch in range(cfg.epochs):
            opt.zero_grad()
            loss = (sq_err(fit_t).mean(0) / scale).mean()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            with torch.no_grad():
                val = float((sq_err(val_t).mean(0) / scale).mean())
            if val < best[0] - 1e-6:
                best = (val, epoch, [s.detach().clone() for s in net.state_dict().values()])
            elif epoch - best[1] >= cfg.patience:
                break
        net.load_state_dict(dict(zip(net.state_dict().keys(), best[2], strict=True)))
        self.w1 = hidden.weight.detach().double().numpy().T.copy()
        self.b1 = hidden.bias.detach().double().numpy().copy()
        self.w2 = head.weight.detach().double().numpy().T.copy()
        self.b2 = head.bias.detach().double().numpy().copy()
        with torch.no_grad():
            val_se = sq_err(val_t).mean(0).sqrt().tolist()
        w_val = self.weights(feats[val_idx])
        self.log = PriorGateLog(
            seconds=time.perf_counter() - start,
            n_fit=len(fit_idx),
            n_val=len(val_idx),
            best_epoch=best[1],
            val_rmse_km=[float(v) for v in val_se],
            val_best_prior_rmse_km=[
                float(v)
                for v in ((p[val_idx] - y[val_idx][:, None]) ** 2)
                .sum(-1)
                .mean(0)
                .min(0)
                .values.sqrt()
            ],
            mean_weights=w_val.mean(axis=0).tolist(),
        )


class DeadReckoningFixes:
    """Dead reckoning from the current velocity: the speed and course of the last 15 minutes of
    fixes (positions-only data such as tracktable), or the reported SOG/COG where present."""

    name = "dead reckoning (current velocity)"
    family = "kinematic"
    uses_leads = True

    def fit(self, train: Windows) -> None:
        """Nothing to learn."""

    def fit_samples(self, train: SampleSet) -> None:
        """Nothing to learn."""

    def predict(
        self,
        hist_lat_deg: FloatArray,
        hist_lon_deg: FloatArray,
        sog_kn: FloatArray,
        cog_deg: FloatArray,
        steps: int,
    ) -> tuple[FloatArray, FloatArray]:
        """Needs lead positions: use :meth:`predict_samples`."""
        raise TypeError("DeadReckoningFixes forecasts a SampleSet with lead positions")

    def predict_samples(self, samples: SampleSet, steps: int) -> tuple[FloatArray, FloatArray]:
        """``(lat, lon)`` ``[S, steps]``."""
        speed, course = _velocity(samples, reported=True)
        p_lat, p_lon = prior_forecasts(samples.hist_lat, samples.hist_lon, speed, course, steps)
        return p_lat[:, 1], p_lon[:, 1]
