"""Training the gated CNN-PPO actor: window states, scoring, the supervised warm start, the MDP.

The actor (:class:`training.model.networks.GatedActor`) reads the rasters of
:mod:`service.core.features`, the state vector and the four priors of :mod:`service.core.state`,
and moves by a learnt blend of the priors plus a bounded learnt correction.

- :func:`window_states`: the state of every window, from the fine track of its voyage's per-minute
  points (the service computes the same from its stored fixes).
- :func:`gated_horizon_errors_km`: autoregressive errors through
  :func:`service.core.rollout.rollout_state`, the loop the service runs.
- :func:`train_supervised_gated`: the supervised warm start. The model is rolled out over the fit
  windows (its own predictions fed back, as served) and regressed, step by step, on the move that
  would have reached the true position from where it stood (DAgger-style rounds, Ross et al. 2011,
  arXiv:1011.0686), with random mirror images (rasters flipped left-right, right-handed columns
  negated). Its mean 1 h training error is the reward threshold delta.
- :class:`StateVoyageEnv`: :class:`training.model.environment.VoyageEnv` whose observations are
  packed (rasters, state with the step index, priors in the rolled window's frame), for PPO.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Final, Protocol

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.features import FeatureConfig, build_features, decode_action, to_frame
from service.core.geodesy import FloatArray, haversine_km, to_local_km
from service.core.priors import local_km
from service.core.rollout import MapPatches, StatePolicy, rollout_state, step_positions
from service.core.state import (
    INPUT_NAMES,
    PRIOR_NAMES,
    RIGHT_HANDED,
    StateBatch,
    priors_in_frame,
    state_vector,
    with_step,
)
from training.evaluation.scoring import rollout_score_km
from training.model.environment import VoyageEnv
from training.model.networks import GatedActor, GatedConfig, blend_priors, pack_obs

if TYPE_CHECKING:
    import polars as pl

    from training.data.dataset import Windows

ORIGIN = HISTORY_STEPS


class WindowRows(Protocol):
    """Traffic-map channels by window row (``training.data.traffic_windows.WindowMapPatches``)."""

    def patch_rows(
        self,
        rows: npt.ArrayLike,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        heading: npt.ArrayLike,
    ) -> npt.NDArray[np.float32]: ...


RIGHT_COLUMNS = [INPUT_NAMES.index(n) for n in RIGHT_HANDED]


#: Report intervals a thinned fine track emulates, in 5-minute fine steps (10 and 15 minutes).
THIN_STEPS: tuple[int, ...] = (2, 3)


def thin_fine_tracks(
    lat: npt.NDArray[np.float64],
    lon: npt.NDArray[np.float64],
    rng: np.random.Generator,
    share: float,
    steps: tuple[int, ...] = THIN_STEPS,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Fine tracks ``[S, FINE_POINTS]`` as a sparser feed would give them, for a random
    ``share`` of the rows: only every ``k``-th point back from the origin (``k`` drawn from
    ``steps``; the origin, the latest report, and the oldest point are always kept) survives,
    and the points between are interpolated linearly in time, as the service's
    :func:`service.core.state.fine_track` interpolates between stored reports. Training on a
    mix of cadences is meant to keep the model's state inputs (velocity chord, straightness,
    back-tests) in the range sparse waters give them."""
    lat, lon = lat.copy(), lon.copy()
    n = lat.shape[1]
    rows = np.flatnonzero(rng.random(lat.shape[0]) < share)
    ks = rng.choice(np.asarray(steps), size=rows.size)
    for k in steps:
        sel = rows[ks == k]
        if sel.size == 0:
            continue
        kept = np.unique(np.r_[0, np.arange(n - 1, -1, -k)])
        b = np.searchsorted(kept, np.arange(n))
        b = np.clip(b, 1, kept.size - 1)
        lo, hi = kept[b - 1], kept[b]
        w = (np.arange(n) - lo) / (hi - lo)
        w = np.where(np.isin(np.arange(n), kept), np.round(w), w)
        for arr in (lat, lon):
            part = arr[sel]
            if arr is lon:  # unwrap around the origin so the interpolation never crosses 180
                part = part[:, -1:] + (part - part[:, -1:] + 180.0) % 360.0 - 180.0
            out = part[:, lo] * (1.0 - w) + part[:, hi] * w
            if arr is lon:
                out = (out + 180.0) % 360.0 - 180.0
            arr[sel] = out
    return lat, lon


def window_states(
    points: pl.DataFrame,
    windows: Windows,
    config: FeatureConfig,
    thin: tuple[np.random.Generator, float] | None = None,
) -> StateBatch:
    """The state vector and priors of every window at its origin (``thin``: ``(rng, share)``
    of :func:`thin_fine_tracks`, for training windows)."""
    from training.data.dataset import window_fine_tracks

    if len(windows) == 0:
        return state_vector(
            np.zeros((0, 121)), np.zeros((0, 121)), np.zeros(0), np.zeros(0), np.zeros((0, 2))
        )
    lat, lon = window_fine_tracks(points, windows)
    if thin is not None and thin[1] > 0.0:
        lat, lon = thin_fine_tracks(lat, lon, thin[0], thin[1])
    h = ORIGIN + 1
    heading = build_features(windows.lat[:, :h], windows.lon[:, :h], config).heading
    return state_vector(lat, lon, windows.sog_kn, windows.cog_deg, heading)


class GatedTorchPolicy:
    """A :class:`GatedActor` as a :data:`service.core.rollout.StatePolicy` (no gradients)."""

    def __init__(self, actor: GatedActor, *, chunk: int = 4096) -> None:
        self.actor = actor
        self.chunk = chunk

    def __call__(
        self,
        maps: npt.NDArray[np.float32],
        state: npt.NDArray[np.float32],
        priors_km: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        """Deterministic moves ``[B, 2]`` km."""
        was_training = self.actor.training
        self.actor.eval()
        out = np.empty((maps.shape[0], 2), np.float32)
        with torch.no_grad():
            for lo in range(0, maps.shape[0], self.chunk):
                sl = slice(lo, lo + self.chunk)
                out[sl] = self.actor(
                    torch.from_numpy(np.ascontiguousarray(maps[sl], np.float32)),
                    torch.from_numpy(np.ascontiguousarray(state[sl], np.float32)),
                    torch.from_numpy(np.ascontiguousarray(priors_km[sl], np.float32)),
                ).numpy()
        self.actor.train(was_training)
        return out


def gated_horizon_errors_km(
    policy: Callable[..., npt.NDArray[np.floating]],
    windows: Windows,
    states: StateBatch,
    config: FeatureConfig,
    steps: int = MAX_HORIZON_H,
    map_patches: MapPatches | None = None,
) -> FloatArray:
    """``[S, steps]`` haversine errors of the rollout; NaN where no truth exists.
    ``map_patches``: traffic-map channels of the windows (``vts train --traffic-map``)."""
    h = ORIGIN + 1
    lat, lon = rollout_state(
        windows.lat[:, :h], windows.lon[:, :h], states, policy, config, steps, map_patches
    )
    return haversine_km(lat, lon, windows.lat[:, h : h + steps], windows.lon[:, h : h + steps])


@dataclass
class GatedSupervisedConfig:
    """Hyper-parameters of the supervised warm start."""

    rounds: int = 3
    """Roll-out-and-refit rounds (the first rolls out the untrained blend)."""
    epochs_per_round: int = 6
    """Passes over each round's samples."""
    batch_size: int = 256
    """Samples per gradient step."""
    learning_rate: float = 1e-3
    """AdamW step size."""
    weight_decay: float = 1e-3
    """AdamW decoupled weight decay."""
    huber_km: float = 10.0
    """Huber loss transition, km (quadratic below: RMSE is the judged score)."""
    patience: int = 4
    """Epochs without a better validation score before a round stops."""
    min_epochs: int = 3
    """Epochs of the first round before the validation score may pick a checkpoint (0: the
    untrained blend and every epoch may be picked; capped at ``epochs_per_round``, so the first
    round's last epoch can always be picked). A member stopped on the untrained blend or after
    one epoch is an under-trained outlier the ensemble's median cannot always absorb: 3 was
    measured on the rotations (reports/cnn-ppo-cross-region.md)."""
    mirror: bool = True
    """Random mirror images per batch."""
    max_steps_per_epoch: int | None = None
    """Cap on gradient steps per epoch (smoke runs)."""
    seed: int = 0
    """Seed of torch and of the batch order."""
    mirror_negate_channels: tuple[int, ...] = ()
    """Raster channels whose sign flips in a mirror image (the traffic map's v_right, lane_sin2)."""
    raster_dropout: float = 0.0
    """Probability, per training sample, that its rasters are zeroed (modality dropout): the
    state and the priors must carry the move on their own and the rasters only refine it.
    Forecasting always sees the rasters."""
    horizon_weighting: str = "best_prior"
    """``none``: every rolled step's squared error counts alike (the 4 h steps dominate);
    ``best_prior``: step ``k``'s loss is divided by the best single prior's mean squared error at
    ``k + 1`` h on the fit windows (the judged metric is RMSE over that prior, per horizon)."""
    gate_logit_l2: float = 0.1
    """Weight of the mean squared (centred) gate logit in the loss: keeps the softmax out of
    saturation, where a gate stuck on one prior gets no gradient (the seed outliers: every
    vessel stay-put, val ratio 1.00)."""
    gate_logit_centre: str = "bias"
    """What :attr:`gate_logit_l2` pulls the gate towards: ``mean``, the uniform blend of the
    priors (each logit minus their mean); ``bias``, the gate head's own learnt bias (each
    logit minus that bias, then centred), so only the vessel-dependent part of the gate is
    penalised and an uncertain vessel gets the blend the fit windows prefer on average, not
    the uniform one. ``bias`` since the centroid prior (reports/centroid-prior/README.md): the
    uniform blend gives every vessel a quarter of the move back to its centroid, and with
    ``mean`` the centroid prior scored -1.8 % on the rotations against -3.4 % with ``bias``
    (``bias`` alone, with the three priors before it, +0.5 %)."""
    correction_l2: float = 0.5
    """Weight of the mean squared correction (km^2) in the loss: the correction must pay for
    itself (a constant correction learnt in one region is a bias in the next)."""
    val_metric: str = "ratio"
    """Early-stopping score: ``rmse`` (RMSE averaged over 1-4 h, km), ``ratio`` (the mean over
    horizons of RMSE / the best single prior's validation RMSE, the judged metric) or
    ``worst_ratio`` (that ratio per group of the validation windows, e.g. per source file, and
    the worst group's: a checkpoint must do well in every region it has seen; one group when
    none are given)."""
    weight_average: bool = False
    """The warm start's result is the mean of the weights after every epoch past ``min_epochs``
    (stochastic weight averaging, Izmailov et al. 2018, arXiv:1803.05407, taken densely as SWAD
    does for domain generalisation, Cha et al. 2021, arXiv:2102.08604) instead of the epoch that
    scored best on validation; validation still stops each round and picks what the next round
    rolls out."""
    # Defaults (best_prior weighting, ratio validation, gate-logit 0.1, correction 0.5, with
    # GatedConfig.correction_speed_kmh 10) chosen by the reduced-budget rotation study of
    # reports/cnn-ppo-cross-region.md (3 seeds x 4 rotations per candidate).

    def __post_init__(self) -> None:
        if self.gate_logit_centre not in ("mean", "bias"):
            raise ValueError(
                f"gate_logit_centre must be 'mean' or 'bias', got {self.gate_logit_centre!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (without ``mirror_negate_channels`` when empty: no traffic map)."""
        out = asdict(self)
        if not out["mirror_negate_channels"]:
            del out["mirror_negate_channels"]
        return out


def prior_rmse_km(
    windows: Windows,
    states: StateBatch,
    config: FeatureConfig,
    map_patches: MapPatches | None = None,
) -> npt.NDArray[np.float64]:
    """``[len(PRIOR_NAMES), MAX_HORIZON_H]`` RMSE of each prior (always taking it) through the
    gated rollout."""
    out = np.empty((len(PRIOR_NAMES), MAX_HORIZON_H))
    for k in range(len(PRIOR_NAMES)):
        errs = gated_horizon_errors_km(
            prior_policy(k), windows, states, config, map_patches=map_patches
        )
        out[k] = np.sqrt(np.nanmean(errs**2, axis=0))
    return out


#: Early-stopping scores (:attr:`GatedSupervisedConfig.val_metric`).
VAL_METRICS: Final = ("rmse", "ratio", "worst_ratio")


class ValidationScore:
    """The early-stopping score of a gated policy on validation windows (lower is better):
    ``rmse`` the RMSE averaged over 1-4 h (km); ``ratio`` the mean over horizons of RMSE / the
    best single prior's RMSE on the same windows; ``worst_ratio`` that ratio within each group
    of ``groups`` (``[len(windows)]`` labels; None: one group), the largest."""

    def __init__(
        self,
        metric: str,
        windows: Windows,
        states: StateBatch,
        config: FeatureConfig,
        map_patches: MapPatches | None = None,
        groups: npt.NDArray[np.str_] | None = None,
    ) -> None:
        assert metric in VAL_METRICS, f"unknown validation metric {metric!r}"
        self.metric = metric
        self.windows, self.states, self.config = windows, states, config
        self.map_patches = map_patches
        labels = np.zeros(len(windows), np.int64) if groups is None else np.asarray(groups)
        assert labels.shape == (len(windows),), "one group label per validation window"
        if metric != "worst_ratio":
            labels = np.zeros(len(windows), np.int64)
        self.masks = [labels == g for g in np.unique(labels)]
        self.best_prior: list[npt.NDArray[np.float64]] = []
        if metric != "rmse":
            prior_errs = [
                gated_horizon_errors_km(
                    prior_policy(k), windows, states, config, map_patches=map_patches
                )
                for k in range(len(PRIOR_NAMES))
            ]
            self.best_prior = [
                np.min([np.sqrt(np.nanmean(e[m] ** 2, axis=0)) for e in prior_errs], axis=0)
                for m in self.masks
            ]

    def __call__(self, policy: StatePolicy) -> float:
        errs = gated_horizon_errors_km(
            policy, self.windows, self.states, self.config, map_patches=self.map_patches
        )
        if self.metric == "rmse":
            return rollout_score_km(errs)
        ratios = [
            float(np.nanmean(np.sqrt(np.nanmean(errs[m] ** 2, axis=0)) / np.maximum(b, 1e-6)))
            for m, b in zip(self.masks, self.best_prior, strict=True)
        ]
        return max(ratios)


def gate_logit_penalty(logits: torch.Tensor, bias: torch.Tensor, centre: str) -> torch.Tensor:
    """The mean squared gate logit ``[B, P]`` after centring
    (:attr:`GatedSupervisedConfig.gate_logit_centre`): ``mean``, each row minus its mean (zero
    at the uniform blend); ``bias``, minus the gate head's ``bias`` ``[P]`` first (zero where
    the gate gives the blend the head's bias alone gives, and no gradient reaches the bias)."""
    centred = logits - bias if centre == "bias" else logits
    centred = centred - centred.mean(dim=1, keepdim=True)
    return centred.pow(2).mean()


def prior_policy(k: int) -> StatePolicy:
    """The gated rollout's policy that always takes prior ``k`` (a kinematic baseline)."""

    def policy(
        maps: npt.NDArray[np.float32],
        state: npt.NDArray[np.float32],
        priors: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        return np.asarray(priors[:, k, :], np.float32)

    return policy


@dataclass
class GatedSupervisedResult:
    """What :func:`train_supervised_gated` returns."""

    actor: GatedActor
    delta_km: float
    """Mean 1 h haversine error on the fit windows (the PPO reward threshold)."""
    val_score_km: float
    """Best validation score (RMSE averaged over 1-4 h), km."""
    train_time_s: float
    curve: list[dict[str, float]] = field(default_factory=list)


def rollout_samples(
    actor: GatedActor,
    windows: Windows,
    states: StateBatch,
    config: FeatureConfig,
    map_patches: MapPatches | None = None,
) -> dict[str, npt.NDArray[np.float32]]:
    """Inputs and targets of every step of the actor's own rollout over ``windows``.

    Step ``k``'s target is the (right, forward) move from the predicted position after ``k`` steps
    to the true position at ``k + 1`` h, so the regression teaches recovery from its own errors.
    """
    policy = GatedTorchPolicy(actor)
    h = ORIGIN + 1
    lat = windows.lat[:, :h].copy()
    lon = windows.lon[:, :h].copy()
    parts: dict[str, list[npt.NDArray[np.float32]]] = {
        "maps": [],
        "state": [],
        "priors": [],
        "y": [],
        "step": [],
    }
    for k in range(MAX_HORIZON_H):
        valid = k < windows.n_future
        batch = build_features(lat, lon, config)
        maps = batch.maps
        extra = None if map_patches is None else map_patches(lat[:, -1], lon[:, -1], batch.heading)
        if extra is not None:
            maps = np.concatenate([maps, np.asarray(extra, np.float32)], axis=1)
        state_k = with_step(states.values, k)
        offset = local_km(windows.lat[:, ORIGIN], windows.lon[:, ORIGIN], lat[:, -1], lon[:, -1])
        priors = priors_in_frame(states, batch.heading, offset)
        east, north = to_local_km(
            lat[:, -1], lon[:, -1], windows.lat[:, h + k], windows.lon[:, h + k]
        )
        target = to_frame(np.stack([east, north], -1), batch.heading)
        parts["maps"].append(maps[valid])
        parts["state"].append(state_k[valid])
        parts["priors"].append(priors[valid])
        parts["y"].append(target[valid].astype(np.float32))
        parts["step"].append(np.full(int(valid.sum()), k, np.float32))
        move = decode_action(batch, policy(maps, state_k, priors), config)
        nxt_lat, nxt_lon = step_positions(lat[:, -1], lon[:, -1], move)
        lat = np.concatenate([lat[:, 1:], nxt_lat[:, None]], axis=1)
        lon = np.concatenate([lon[:, 1:], nxt_lon[:, None]], axis=1)
    return {name: np.concatenate(v) for name, v in parts.items()}


def mirror_batch(
    maps: torch.Tensor,
    state: torch.Tensor,
    priors: torch.Tensor,
    y: torch.Tensor,
    flip: torch.Tensor,
    negate_channels: tuple[int, ...] = (),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The samples selected by ``flip`` [B] mirrored across their forward axis (raster channels
    ``negate_channels`` also change sign: right-handed map channels)."""
    f = flip.float()
    sign = 1.0 - 2.0 * f
    maps = torch.where(flip[:, None, None, None], maps.flip(-1), maps)
    if negate_channels:
        maps = maps.clone()
        maps[:, list(negate_channels)] = maps[:, list(negate_channels)] * sign[:, None, None, None]
    state = state.clone()
    state[:, RIGHT_COLUMNS] = state[:, RIGHT_COLUMNS] * sign[:, None]
    priors = priors.clone()
    priors[..., 0] = priors[..., 0] * sign[:, None]
    y = y.clone()
    y[:, 0] = y[:, 0] * sign
    return maps, state, priors, y


def train_supervised_gated(
    fit: Windows,
    fit_states: StateBatch,
    config: GatedSupervisedConfig,
    *,
    gated: GatedConfig,
    feature_config: FeatureConfig,
    val: Windows,
    val_states: StateBatch,
    log: Callable[[str], None] | None = None,
    fit_patches: MapPatches | None = None,
    val_patches: MapPatches | None = None,
    init: GatedActor | None = None,
    val_groups: npt.NDArray[np.str_] | None = None,
) -> GatedSupervisedResult:
    """Fit the gated actor by rounds of roll-out and regression; keep the best on validation.
    ``val_groups``: ``[len(val)]`` a group label per validation window, for
    ``config.val_metric == "worst_ratio"`` (:class:`ValidationScore`).
    ``fit_patches`` / ``val_patches``: traffic-map channels of the windows (``--traffic-map``).
    ``init``: fine-tune a copy of this actor (of config ``gated``) instead of a new one; it is
    then a checkpoint like any other (``min_epochs`` does not apply), so the result is never
    worse on ``val`` than the model it started from."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    if init is not None and init.config != gated:
        raise ValueError(f"init actor's config {init.config} is not {gated}")
    actor = GatedActor(gated) if init is None else copy.deepcopy(init)
    optimizer = torch.optim.AdamW(
        actor.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    loss_fn = nn.HuberLoss(delta=config.huber_km, reduction="none")
    start = time.perf_counter()
    assert config.horizon_weighting in ("none", "best_prior"), config.horizon_weighting
    assert config.val_metric in VAL_METRICS, config.val_metric
    step_weight = torch.ones(MAX_HORIZON_H)
    if config.horizon_weighting == "best_prior":
        best_mse = prior_rmse_km(fit, fit_states, feature_config, fit_patches).min(axis=0) ** 2
        w = best_mse.mean() / np.maximum(best_mse, 1e-6)
        step_weight = torch.from_numpy((w / w.mean()).astype(np.float32))
    scorer = ValidationScore(
        config.val_metric, val, val_states, feature_config, val_patches, val_groups
    )

    def score(a: GatedActor) -> float:
        return scorer(GatedTorchPolicy(a))

    best_state = copy.deepcopy(actor.state_dict())
    best = score(actor)
    curve: list[dict[str, float]] = [{"round": 0.0, "epoch": 0.0, "val_score_km": best}]
    min_epochs = 0 if init is not None else min(config.min_epochs, config.epochs_per_round)
    if min_epochs > 0:
        best = float("inf")
    averaged: dict[str, torch.Tensor] = {}  # config.weight_average: the running mean
    n_averaged = 0
    for rnd in range(1, config.rounds + 1):
        samples = rollout_samples(actor, fit, fit_states, feature_config, fit_patches)
        x_maps = torch.from_numpy(samples["maps"])
        x_state = torch.from_numpy(samples["state"])
        x_priors = torch.from_numpy(samples["priors"])
        y_all = torch.from_numpy(samples["y"])
        w_all = step_weight[torch.from_numpy(samples["step"]).long()]
        n = y_all.shape[0]
        steps = max(1, n // config.batch_size)
        if config.max_steps_per_epoch is not None:
            steps = min(steps, config.max_steps_per_epoch)
        stale = 0
        for epoch in range(1, config.epochs_per_round + 1):
            actor.train()
            order = torch.from_numpy(rng.permutation(n))
            losses = []
            for s in range(steps):
                idx = order[s * config.batch_size : (s + 1) * config.batch_size]
                maps, state, priors, y = x_maps[idx], x_state[idx], x_priors[idx], y_all[idx]
                if config.mirror:
                    flip = torch.from_numpy(rng.random(idx.shape[0]) < 0.5)
                    maps, state, priors, y = mirror_batch(
                        maps, state, priors, y, flip, config.mirror_negate_channels
                    )
                if config.raster_dropout > 0.0:
                    drop = torch.from_numpy(rng.random(idx.shape[0]) < config.raster_dropout)
                    maps = torch.where(drop[:, None, None, None], torch.zeros_like(maps), maps)
                logits, correction = actor.logits_and_correction(maps, state, priors)
                weights = torch.softmax(actor.gate_logits(logits, state), dim=-1)
                move = blend_priors(weights, priors) + correction
                per = loss_fn(move, y).mean(dim=1) * w_all[idx]
                loss = per.mean()
                if config.gate_logit_l2 > 0.0:
                    penalty = gate_logit_penalty(
                        logits, actor.gate_head.bias, config.gate_logit_centre
                    )
                    loss = loss + config.gate_logit_l2 * penalty
                if config.correction_l2 > 0.0:
                    loss = loss + config.correction_l2 * correction.pow(2).mean()
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(actor.parameters(), 5.0)
                optimizer.step()
                losses.append(float(loss.detach()))
            val_score = score(actor)
            curve.append(
                {
                    "round": float(rnd),
                    "epoch": float(epoch),
                    "loss": float(np.mean(losses)),
                    "val_score_km": val_score,
                    "wall_s": time.perf_counter() - start,
                }
            )
            early = rnd == 1 and epoch < min_epochs
            if val_score < best and not early:
                best, stale = val_score, 0
                best_state = copy.deepcopy(actor.state_dict())
            elif not early:
                stale += 1
            if config.weight_average and not early:
                n_averaged += 1
                with torch.no_grad():
                    for name, p in actor.named_parameters():
                        if name in averaged:
                            averaged[name] += (p.detach() - averaged[name]) / n_averaged
                        else:
                            averaged[name] = p.detach().clone()
            if log is not None:
                log(
                    f"gated warm start round {rnd} epoch {epoch}: {n:,} samples, loss "
                    f"{curve[-1]['loss']:.3f}, val {val_score:.3f} km (best {best:.3f})"
                )
            if stale >= config.patience:
                break
        actor.load_state_dict(best_state)  # the next round rolls out the best so far
    if averaged:
        actor.load_state_dict({**actor.state_dict(), **averaged})
        best = score(actor)
        curve.append({"round": float(config.rounds), "epoch": 0.0, "val_score_km": best})
    actor.eval()
    errs = gated_horizon_errors_km(
        GatedTorchPolicy(actor), fit, fit_states, feature_config, 1, fit_patches
    )
    delta = float(np.nanmean(errs[:, 0]))
    return GatedSupervisedResult(
        actor=actor,
        delta_km=delta,
        val_score_km=best,
        train_time_s=time.perf_counter() - start,
        curve=curve,
    )


class StateVoyageEnv(VoyageEnv):
    """:class:`VoyageEnv` with packed observations for the gated actor.

    Each slot keeps its episode's origin state; every observation is the rolled window's rasters,
    that state with the step index, and the priors in the rolled window's frame
    (:func:`training.model.networks.pack_obs`). Actions are the hourly move (feature prior
    ``none``). Windows are not augmented here (mirror images are the warm start's).
    """

    def __init__(
        self,
        windows: Windows,
        states: StateBatch,
        config: FeatureConfig,
        delta_km: float,
        map_patches: WindowRows | None = None,
        map_channels: int = 0,
        **kw: Any,
    ) -> None:
        assert config.prior == "none", "the gated actor's action is the move itself (prior none)"
        kw["augment"] = False
        super().__init__(windows, config, delta_km, **kw)
        self.states = states
        self.map_patches = map_patches
        """Traffic-map channels of the windows by row (``--traffic-map``), ``map_channels`` wide."""
        self.map_channels = map_channels if map_patches is not None else 0
        self._slot_rows = np.zeros(self.num_envs, np.int64)
        self._origin = np.zeros((2, self.num_envs))
        """Each slot's origin (lat, lon): where the centroid prior's target is measured from."""

    @property
    def observation_shape(self) -> tuple[int, ...]:  # type: ignore[override]
        """``(obs_dim,)`` of one packed observation."""
        c, n = self.config.channels + self.map_channels, self.config.grid_n
        return (c * n * n + self.states.values.shape[1] + MAX_HORIZON_H + 2 * len(PRIOR_NAMES),)

    def _reset_slots(self, slots: npt.NDArray[np.int64]) -> None:
        if slots.size == 0:
            return
        pick = self.rng.integers(0, len(self.windows), slots.size)
        w = self.windows.subset(pick)
        h = HISTORY_STEPS + 1
        self._win_lat[slots] = w.lat[:, :h]
        self._win_lon[slots] = w.lon[:, :h]
        self._fut_lat[slots] = w.lat[:, h:]
        self._fut_lon[slots] = w.lon[:, h:]
        self._n_steps[slots] = np.minimum(np.asarray(w.n_future, np.int64), self.max_steps)
        self._k[slots] = 0
        self._slot_rows[slots] = pick
        self._origin[:, slots] = w.lat[:, h - 1], w.lon[:, h - 1]

    def _observe(self) -> npt.NDArray[np.float32]:  # type: ignore[override]
        self._batch = build_features(self._win_lat, self._win_lon, self.config)
        st = self.states.subset(self._slot_rows)
        state = np.concatenate(
            [st.values, np.eye(MAX_HORIZON_H, dtype=np.float32)[np.minimum(self._k, 3)]], axis=1
        )
        offset = local_km(
            self._origin[0], self._origin[1], self._win_lat[:, -1], self._win_lon[:, -1]
        )
        priors = priors_in_frame(st, self._batch.heading, offset)
        maps = self._batch.maps
        if self.map_patches is not None:
            extra = self.map_patches.patch_rows(
                self._slot_rows, self._win_lat[:, -1], self._win_lon[:, -1], self._batch.heading
            )
            maps = np.concatenate([maps, extra], axis=1)
        packed = pack_obs(torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors))
        return packed.numpy()
