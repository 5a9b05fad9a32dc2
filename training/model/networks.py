"""The CNN actor-critic of CNN-PPO: C1 3x3 conv, C2 2x2 conv, F1 fully connected (the paper).

States are the ``[B, C, N, N]`` displacement maps of :mod:`service.core.features`. The backbone is

    C1: Conv2d(C -> c1_channels, c1_kernel, stride c1_stride, same padding) + ReLU
    C2: Conv2d(c1_channels -> c2_channels, c2_kernel, stride c2_stride) + ReLU
    F1: Linear(flattened -> hidden) + ReLU

with the flattened size found by a dry forward pass (stable-baselines3's ``NatureCNN`` habit), not
by hand arithmetic, so every kernel of the ablation builds without edits. Strides keep the raster
small: at N = 32 the 10 x 32 x 32 input becomes 32 x 8 x 8 before F1.

Heads:
- the actor is a diagonal Gaussian over the 2-d action (right, forward km in the window's frame, a
  correction to the feature prior) with a tanh-bounded mean ``tanh(W h + b) * scale_km`` and a
  state-independent log standard deviation (cleanrl's ``ppo_continuous_action``); its last layer
  starts near zero, so an untrained actor already returns the prior (constant velocity);
- the critic is a linear value head on its own copy of the backbone (stable-baselines3's
  ``share_features_extractor=False``), so large early value errors cannot disturb the features the
  actor was warm-started with.

The supervised CNN baseline is the same :class:`Actor` trained by regression on its mean.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.distributions import Normal

from service.core.ais import MAX_HORIZON_H, MAX_STEP_KM
from service.core.priors import LOOKBACKS_H
from service.core.state import BACKTEST_METHODS, INPUT_NAMES, PRIOR_NAMES, STEP_NAMES


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the CNN; the input shape comes from the feature configuration."""

    in_channels: int = 10
    """Maps per state (one per hourly displacement)."""
    grid_n: int = 32
    """Raster side length in cells."""
    c1_kernel: int = 3
    """C1 kernel side (the paper: 3)."""
    c2_kernel: int = 2
    """C2 kernel side (the paper: 2)."""
    c1_channels: int = 16
    """C1 output channels."""
    c2_channels: int = 32
    """C2 output channels."""
    c1_stride: int = 2
    """C1 stride (halves the raster)."""
    c2_stride: int = 2
    """C2 stride (halves it again)."""
    hidden: int = 128
    """F1 width."""
    scale_km: float = MAX_STEP_KM
    """The actor's mean is ``tanh(.) * scale_km`` km per component."""
    init_log_std: float = 0.0
    """Initial log of the Gaussian's standard deviation in km (0: 1 km)."""
    input_scale: float = 1.0
    """Factor applied to the maps inside the network (and so inside the exported graph)."""
    prior_gate: bool = False
    """Add a learnt gate g in [0, 1] that blends the feature prior (constant velocity) towards
    stay-put: action = tanh(.) * scale_km - g * last move, the last move read back from the
    newest map (its centroid). g = 0 trusts the prior, g = 1 stops the vessel."""
    span_km: float = MAX_STEP_KM
    """Half-width of the raster (the feature configuration's span_km), for the centroid."""
    straightness_steps: int = 0
    """0: off. k > 0: keep only the fraction s**straightness_power of the constant-velocity
    prior, s = |sum of the last k hourly moves| / sum of their lengths (1 on a straight track, 0
    for a vessel that came back to where it was, read from the window's own maps); the rest of the
    prior is blended towards stay-put. Evidence every vessel carries in any waters, unlike a
    learnt gate, which only knows the traffic it was trained on."""
    straightness_power: float = 1.0
    """Exponent p of the straightness keep factor (larger: stop sooner)."""
    correction_scale: float = 1.0
    """Shrinkage lambda of the learnt correction: the network's tanh output is multiplied by it
    (1: as trained; below 1 pulls the action towards the kinematic prior). Set after training."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for checkpoints and the training log."""
        return asdict(self)


class Backbone(nn.Module):
    """C1 -> C2 -> F1 feature extractor; ``out_dim`` features per state."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(
                config.in_channels,
                config.c1_channels,
                config.c1_kernel,
                stride=config.c1_stride,
                padding=config.c1_kernel // 2,
            ),
            nn.ReLU(),
            nn.Conv2d(config.c1_channels, config.c2_channels, config.c2_kernel, config.c2_stride),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():  # dry forward pass: the flattened size for F1
            dummy = torch.zeros(1, config.in_channels, config.grid_n, config.grid_n)
            n_flat = int(self.convs(dummy).shape[1])
        assert n_flat > 0, f"the convolutions leave nothing of a {config.grid_n}-cell raster"
        self.n_flat = n_flat
        self.fc = nn.Sequential(nn.Linear(n_flat, config.hidden), nn.ReLU())
        self.out_dim = config.hidden
        self.register_buffer("input_scale", torch.tensor(float(config.input_scale)))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B, hidden]`` features of ``[B, C, N, N]`` states."""
        scale: torch.Tensor = self.input_scale  # type: ignore[assignment]
        out: torch.Tensor = self.fc(self.convs(maps * scale))
        return out


class Actor(nn.Module):
    """Gaussian policy: tanh-bounded mean (km) and a state-independent log-std."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = Backbone(config)
        self.mean_head = nn.Linear(self.backbone.out_dim, 2)
        nn.init.orthogonal_(self.mean_head.weight, gain=0.01)
        nn.init.zeros_(self.mean_head.bias)
        self.log_std = nn.Parameter(torch.full((2,), float(config.init_log_std)))
        self.register_buffer("scale_km", torch.tensor(float(config.scale_km)))
        self.register_buffer(  # from the config, not the weights: set after training
            "correction_scale", torch.tensor(float(config.correction_scale)), persistent=False
        )
        self.gate_head: nn.Linear | None = None
        if config.prior_gate:
            self.gate_head = nn.Linear(self.backbone.out_dim, 1)
            nn.init.orthogonal_(self.gate_head.weight, gain=0.01)
            nn.init.constant_(self.gate_head.bias, -4.0)  # g ~ 0.02: start on the prior
        assert 0 <= config.straightness_steps <= config.in_channels, "straightness_steps > maps"
        if config.prior_gate or config.straightness_steps > 0:
            cell = 2.0 * config.span_km / config.grid_n
            centres = (torch.arange(config.grid_n, dtype=torch.float32) + 0.5) * cell
            self.register_buffer("cell_centres_km", centres - config.span_km)

    def moves_km(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B, C, 2]`` (right, forward) km of every map's centroid (the hourly moves)."""
        centres: torch.Tensor = self.cell_centres_km  # type: ignore[assignment]
        mass = maps.sum(dim=(2, 3)).clamp_min(1e-6)
        right = (maps.sum(dim=2) * centres).sum(-1) / mass
        forward = (maps.sum(dim=3) * centres).sum(-1) / mass
        return torch.stack([right, forward], dim=-1)

    def straightness(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B]`` in [0, 1]: |sum| / sum |.| of the newest ``straightness_steps`` moves."""
        moves = self.moves_km(maps)[:, -self.config.straightness_steps :]
        path = torch.linalg.vector_norm(moves, dim=-1).sum(dim=1)
        net = torch.linalg.vector_norm(moves.sum(dim=1), dim=-1)
        return (net / path.clamp_min(1e-3)).clamp(0.0, 1.0)

    def last_move_km(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B, 2]`` (right, forward) km of the newest map's centroid (its hourly move).

        Exact for bilinear maps of moves inside the raster (the prior of the feature code)."""
        newest = maps[:, -1]
        centres: torch.Tensor = self.cell_centres_km  # type: ignore[assignment]
        mass = newest.sum(dim=(1, 2)).clamp_min(1e-6)
        right = (newest.sum(dim=1) * centres).sum(-1) / mass
        forward = (newest.sum(dim=2) * centres).sum(-1) / mass
        return torch.stack([right, forward], dim=-1)

    def mean(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B, 2]`` deterministic action in km: ``tanh(W h + b) * scale_km`` (minus the gated
        last move with ``prior_gate``)."""
        scale: torch.Tensor = self.scale_km  # type: ignore[assignment]
        shrink: torch.Tensor = self.correction_scale  # type: ignore[assignment]
        h = self.backbone(maps)
        out = torch.tanh(self.mean_head(h)) * scale * shrink
        if self.gate_head is None and self.config.straightness_steps == 0:
            return out
        # Fraction of the constant-velocity prior kept; the rest is blended towards stay-put.
        keep = torch.ones_like(out[:, :1])
        if self.gate_head is not None:
            keep = keep * (1.0 - torch.sigmoid(self.gate_head(h)))
        if self.config.straightness_steps > 0:
            s = self.straightness(maps).unsqueeze(-1)
            keep = keep * s.pow(self.config.straightness_power)
        return out - (1.0 - keep) * self.last_move_km(maps)

    def distribution(self, maps: torch.Tensor) -> Normal:
        """The policy's diagonal Gaussian over actions for each state."""
        mean = self.mean(maps)
        return Normal(mean, self.log_std.exp().expand_as(mean))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """The deterministic action (what the service runs)."""
        return self.mean(maps)


class Critic(nn.Module):
    """State-value head on its own backbone."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.backbone = Backbone(config)
        self.value_head = nn.Linear(self.backbone.out_dim, 1)
        nn.init.orthogonal_(self.value_head.weight, gain=1.0)
        nn.init.zeros_(self.value_head.bias)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B]`` value estimates."""
        out: torch.Tensor = self.value_head(self.backbone(maps)).squeeze(-1)
        return out


class ActorCritic(nn.Module):
    """The CNN-PPO agent: an :class:`Actor` and a :class:`Critic`."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = Actor(config)
        self.critic = Critic(config)

    def get_value(self, maps: torch.Tensor) -> torch.Tensor:
        """``[B]`` state values."""
        out: torch.Tensor = self.critic(maps)
        return out

    def get_action_and_value(
        self, maps: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or score) actions: ``(action [B, 2], log_prob [B], entropy [B], value [B])``."""
        dist = self.actor.distribution(maps)
        if action is None:
            action = dist.sample()
        return (
            action,
            dist.log_prob(action).sum(-1),
            dist.entropy().sum(-1),
            self.critic(maps),
        )

    def warm_start(self, actor: Actor) -> None:
        """Copy a supervised actor's weights in; the critic's backbone starts from the same CNN."""
        self.actor.load_state_dict(actor.state_dict())
        self.critic.backbone.load_state_dict(actor.backbone.state_dict())


def with_correction_scale(actor: Actor, correction_scale: float) -> Actor:
    """A copy of ``actor`` (eval mode) whose learnt correction is shrunk by ``correction_scale``."""
    config = replace(actor.config, correction_scale=float(correction_scale))
    out = Actor(config)
    out.load_state_dict(actor.state_dict())
    out.eval()
    return out


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def save_actor(path: Path, actor: Actor, extra: dict[str, Any] | None = None) -> None:
    """Write an actor's weights, its :class:`NetworkConfig` and ``extra`` JSON-ready metadata."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"network": actor.config.to_dict(), "state_dict": actor.state_dict(), "extra": extra or {}},
        path,
    )


def load_actor(path: Path) -> tuple[Actor, dict[str, Any]]:
    """Inverse of :func:`save_actor`: ``(actor in eval mode, extra)``."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    actor = Actor(NetworkConfig(**blob["network"]))
    actor.load_state_dict(blob["state_dict"])
    actor.eval()
    return actor, dict(blob["extra"])


@dataclass(frozen=True)
class GatedConfig:
    """Sizes of the gated actor: the paper's CNN on the rasters fused with an MLP on the state.

    The actor's move for one hour is ``sum_i softmax(gate)_i * prior_i + tanh(c) * correction_km``
    over the priors of :mod:`service.core.state` (constant velocity, dead reckoning, stay-put,
    the centroid): the gate and the bounded correction are both learnt and both served.
    """

    in_channels: int = 10
    """Maps per state (one per hourly displacement)."""
    grid_n: int = 16
    """Raster side length in cells."""
    span_km: float = MAX_STEP_KM
    """Half-width of the raster."""
    c1_kernel: int = 3
    """C1 kernel side (the paper: 3)."""
    c2_kernel: int = 2
    """C2 kernel side (the paper: 2)."""
    c1_channels: int = 16
    """C1 output channels."""
    c2_channels: int = 32
    """C2 output channels."""
    hidden: int = 64
    """F1 width (the raster features)."""
    state_dim: int = len(INPUT_NAMES)
    """Columns of the state input (service.core.state.INPUT_NAMES)."""
    state_hidden: int = 64
    """Width of the two-layer state MLP."""
    fuse_hidden: int = 64
    """Width of the layer that fuses raster and state features."""
    n_priors: int = len(PRIOR_NAMES)
    """Priors the gate blends (service.core.state.PRIOR_NAMES)."""
    correction_km: float = 2.0
    """Bound of the learnt correction per component, km (tanh(.) * correction_km)."""
    correction_speed_kmh: float = 10.0
    """0: the correction's bound is ``correction_km`` for every vessel. ``v0 > 0``: the bound is
    ``correction_km * min(1, v / v0)``, ``v`` the longest prior move (km in the hour), so the
    correction is relative to how fast the vessel goes: a vessel whose priors all stand still
    cannot be pushed along an arbitrary heading by a correction learnt on moving traffic.
    Default 10 km/h: chosen on the rotations of reports/cnn-ppo-cross-region.md (the stationary
    harbour craft of the New York time split were moved ~1.9 km per step by a reversing
    correction learnt on shuttles; with the relative bound they stay put)."""
    dropout: float = 0.1
    """Dropout on the raster and state features in training."""
    init_log_std: float = 0.0
    """Initial log of the Gaussian's standard deviation in km (0: 1 km), for PPO."""
    ablate_state: tuple[int, ...] = ()
    """State columns held at zero (the ablation of an input; also in the exported graph)."""
    ablate_rasters: bool = False
    """Hold the rasters at zero (the ablation of the CNN's input)."""
    raster_dropout: float = 0.0
    """Share of the training samples whose rasters are held at zero (modality dropout: the
    network learns to forecast from the state alone and to use the rasters where they add
    something). Training only; the served graph always reads the rasters."""
    evidence_gate: float = 0.0
    """0: the gate's logits are its head's. ``w0 > 0``: each prior's logit also gets
    ``-w_k * backtest(prior, k)``, the prior's own back-test error in this vessel's window
    (the state's ``backtest_<prior>_<k>h`` column, the 3 h one from step 3 on) times a learnt
    weight per forecast step ``k`` that starts at ``w0`` (:func:`evidence_logits`): the priors
    that would have done best on this vessel's earlier hours get more weight in any waters,
    and the head learns what to add to that."""
    evidence_steps: int = MAX_HORIZON_H
    """Forecast steps ``1..evidence_steps`` the evidence term acts on (later steps: the head's
    logits alone). Only read with :attr:`evidence_gate` above 0."""
    evidence_hold_only: bool = False
    """With :attr:`evidence_gate`: the term acts on the priors that hold or bring the vessel back
    (stay-put, the centroid) only, each by its back-test minus the better of constant velocity's
    and dead reckoning's, and leaves the blend of those two moving priors to the head
    (:func:`evidence_logits`)."""
    evidence_boost_only: bool = False
    """With :attr:`evidence_hold_only`: a holding prior's term is only ever a boost, where its
    back-test beat both moving priors' (``min(difference, 0)``); where the moving priors did
    better the head's blend is left as it is (it hedges a ship under way towards its origin,
    which pays at 2-4 h on the open coast: reports/evidence-gate/README.md)."""

    def raster_config(self) -> NetworkConfig:
        """The paper's C1/C2/F1 backbone sizes for the rasters."""
        return NetworkConfig(
            in_channels=self.in_channels,
            grid_n=self.grid_n,
            c1_kernel=self.c1_kernel,
            c2_kernel=self.c2_kernel,
            c1_channels=self.c1_channels,
            c2_channels=self.c2_channels,
            hidden=self.hidden,
            span_km=self.span_km,
        )

    @property
    def obs_dim(self) -> int:
        """Length of one packed observation: rasters, state, priors (the PPO buffers)."""
        return self.in_channels * self.grid_n**2 + self.state_dim + 2 * self.n_priors

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for checkpoints and the training log."""
        out = asdict(self)
        out["ablate_state"] = list(self.ablate_state)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GatedConfig:
        """Inverse of :meth:`to_dict`."""
        # a configuration saved before a field existed has what that field's absence meant
        before = {
            "evidence_gate": 0.0,
            "evidence_steps": MAX_HORIZON_H,
            "evidence_hold_only": False,
        }
        return cls(**{**before, **data, "ablate_state": tuple(data.get("ablate_state", ()))})


def pack_obs(maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor) -> torch.Tensor:
    """``[B, obs_dim]``: rasters, state and priors in one row per state (the PPO buffers)."""
    return torch.cat([maps.flatten(1), state, priors_km.flatten(1)], dim=1)


def unpack_obs(
    obs: torch.Tensor, config: GatedConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of :func:`pack_obs`: ``(maps [B, C, N, N], state [B, D], priors [B, P, 2])``."""
    n_maps = config.in_channels * config.grid_n**2
    maps = obs[:, :n_maps].reshape(-1, config.in_channels, config.grid_n, config.grid_n)
    state = obs[:, n_maps : n_maps + config.state_dim]
    priors = obs[:, n_maps + config.state_dim :].reshape(-1, config.n_priors, 2)
    return maps, state, priors


class StateEncoder(nn.Module):
    """The paper's CNN on the rasters and a two-layer MLP on the state, fused by one layer."""

    def __init__(self, config: GatedConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = Backbone(config.raster_config())
        self.state_mlp = nn.Sequential(
            nn.Linear(config.state_dim, config.state_hidden),
            nn.ReLU(),
            nn.Linear(config.state_hidden, config.state_hidden),
            nn.ReLU(),
        )
        self.drop = nn.Dropout(config.dropout)
        self.fuse = nn.Sequential(
            nn.Linear(config.hidden + config.state_hidden, config.fuse_hidden), nn.ReLU()
        )
        mask = torch.ones(config.state_dim)
        for i in config.ablate_state:
            mask[i] = 0.0
        self.register_buffer("state_mask", mask)
        self.register_buffer("raster_mask", torch.tensor(0.0 if config.ablate_rasters else 1.0))
        self.out_dim = config.fuse_hidden

    def forward(self, maps: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``[B, fuse_hidden]`` features."""
        smask: torch.Tensor = self.state_mask  # type: ignore[assignment]
        rmask: torch.Tensor = self.raster_mask  # type: ignore[assignment]
        if self.training and self.config.raster_dropout > 0.0:
            keep = torch.rand(maps.shape[0], 1, 1, 1, device=maps.device)
            rmask = rmask * (keep >= self.config.raster_dropout).to(maps.dtype)
        h_map = self.backbone(maps * rmask)
        h_state = self.state_mlp(state * smask)
        out: torch.Tensor = self.fuse(self.drop(torch.cat([h_map, h_state], dim=1)))
        return out


def bounded_correction(
    raw: torch.Tensor, priors_km: torch.Tensor, bound_km: torch.Tensor, speed_kmh: float
) -> torch.Tensor:
    """``[..., B, 2]`` the gated actor's learnt correction (km) from its head's raw output
    ``[..., B, 2]``: ``tanh(raw) * bound_km``, shrunk in proportion for vessels whose fastest
    prior ``[B, P, 2]`` moves under ``speed_kmh`` (0: not shrunk). One definition for
    :class:`GatedActor` and the stacked ensemble (:class:`training.model.ensemble.FusedEnsemble`,
    leading member axis)."""
    correction = torch.tanh(raw) * bound_km
    if speed_kmh > 0.0:
        speed = torch.linalg.vector_norm(priors_km, dim=-1).amax(dim=-1, keepdim=True)
        correction = correction * (speed / speed_kmh).clamp(max=1.0)
    return correction


#: How much faster than the other weights the evidence weights learn (their parameter is the
#: weight divided by this): a weight of ~10 takes a change of 1 in the parameter.
EVIDENCE_SCALE = 10.0


def evidence_columns(
    n_priors: int, n_steps: int = MAX_HORIZON_H
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(backtest [E, P], step [E])`` columns of the state input (:data:`INPUT_NAMES`) for the
    first ``n_steps`` forecast steps: for step ``k`` the back-test column of each prior at
    ``min(k, 3)`` h and the step's one-hot column."""
    assert n_priors == len(BACKTEST_METHODS), "the evidence needs a back-test of every prior"
    assert 1 <= n_steps <= MAX_HORIZON_H, f"evidence steps must be 1..{MAX_HORIZON_H}"
    lookback = [min(k, max(LOOKBACKS_H)) for k in range(1, n_steps + 1)]
    backtest = [
        [INPUT_NAMES.index(f"backtest_{m}_{h}h") for m in BACKTEST_METHODS] for h in lookback
    ]
    steps = [INPUT_NAMES.index(name) for name in STEP_NAMES[:n_steps]]
    return torch.tensor(backtest, dtype=torch.long), torch.tensor(steps, dtype=torch.long)


#: Positions of the moving priors (constant velocity, dead reckoning) and of those that hold or
#: bring the vessel back (stay-put, the centroid) in :data:`BACKTEST_METHODS`.
_MOVING = [BACKTEST_METHODS.index("cv"), BACKTEST_METHODS.index("dr")]
_HOLDING = [BACKTEST_METHODS.index("sp"), BACKTEST_METHODS.index("ct")]


def evidence_logits(
    state: torch.Tensor,
    backtest: torch.Tensor,
    steps: torch.Tensor,
    weight: torch.Tensor,
    *,
    hold_only: bool = False,
    boost_only: bool = False,
) -> torch.Tensor:
    """``[..., B, P]`` the evidence term of the gate logits (:attr:`GatedConfig.evidence_gate`):
    ``-w_k * backtest(prior, k)`` at each row's forecast step ``k``, from the state ``[B, D]``,
    the columns of :func:`evidence_columns` and weights ``[E]`` (or ``[K, 1, E]``, a leading
    member axis). ``hold_only`` (:attr:`GatedConfig.evidence_hold_only`): stay-put's and the
    centroid's ``backtest`` minus the smaller of constant velocity's and dead reckoning's, and
    0 for those two; with ``boost_only`` (:attr:`GatedConfig.evidence_boost_only`) that
    difference only where it is negative. One definition for :class:`GatedActor` and the
    stacked ensemble."""
    bt = state[:, backtest]  # [B, H, P]
    onehot = state[:, steps]  # [B, H]
    if hold_only:
        # Written as slices re-concatenated, not as a mask: the traced ONNX graph (and with it the
        # shipped model's sha256 and version) depends on the form; a mask gives the same numbers
        # but another graph, so re-exporting the shipped weights would no longer reproduce it.
        moving = bt[..., _MOVING].amin(dim=-1, keepdim=True)  # [B, H, 1]
        held = bt[..., _HOLDING] - moving
        if boost_only:
            held = held.clamp(max=0.0)
        zero = torch.zeros_like(bt[..., _MOVING])
        parts = {i: held[..., j : j + 1] for j, i in enumerate(_HOLDING)}
        parts.update({i: zero[..., j : j + 1] for j, i in enumerate(_MOVING)})
        bt = torch.cat([parts[i] for i in range(bt.shape[-1])], dim=-1)
    return -((onehot * weight).unsqueeze(-1) * bt).sum(dim=-2)


def blend_priors(weights: torch.Tensor, priors_km: torch.Tensor) -> torch.Tensor:
    """``[..., B, 2]`` the priors ``[B, P, 2]`` weighted by gate weights ``[..., B, P]``."""
    return (weights.unsqueeze(-1) * priors_km).sum(dim=-2)


class GatedActor(nn.Module):
    """Gaussian policy whose mean is the gated blend of the priors plus a bounded correction."""

    def __init__(self, config: GatedConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        self.gate_head = nn.Linear(self.encoder.out_dim, config.n_priors)
        nn.init.orthogonal_(self.gate_head.weight, gain=0.01)
        nn.init.zeros_(self.gate_head.bias)
        self.correction_head = nn.Linear(self.encoder.out_dim, 2)
        nn.init.orthogonal_(self.correction_head.weight, gain=0.01)
        nn.init.zeros_(self.correction_head.bias)
        self.log_std = nn.Parameter(torch.full((2,), float(config.init_log_std)))
        self.register_buffer("correction_km", torch.tensor(float(config.correction_km)))
        if config.evidence_gate > 0.0:
            backtest, steps = evidence_columns(config.n_priors, config.evidence_steps)
            self.register_buffer("evidence_backtest", backtest)
            self.register_buffer("evidence_steps", steps)
            start = config.evidence_gate / EVIDENCE_SCALE
            self.evidence_weight = nn.Parameter(torch.full((config.evidence_steps,), start))

    def evidence(self, state: torch.Tensor) -> torch.Tensor | None:
        """``[B, P]`` the evidence term of the gate logits (None without one): what the gate's
        softmax adds to the head's logits."""
        if self.config.evidence_gate <= 0.0:
            return None
        smask: torch.Tensor = self.encoder.state_mask  # type: ignore[assignment]
        term = evidence_logits(
            state * smask,
            self.evidence_backtest,  # type: ignore[arg-type]
            self.evidence_steps,  # type: ignore[arg-type]
            self.evidence_weight,
            hold_only=self.config.evidence_hold_only,
            boost_only=self.config.evidence_boost_only,
        )
        # scaled after the sum, not the weight first: the export keeps the parameter by name
        # (``vts train --init`` reads it back) instead of folding it into a new constant
        return term * EVIDENCE_SCALE

    def gate_logits(self, logits: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``[B, P]`` the logits the gate's softmax reads: the head's ``logits`` plus the
        evidence term."""
        extra = self.evidence(state)
        return logits if extra is None else logits + extra

    def logits_and_correction(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(the gate head's logits [B, P], correction [B, 2] km)`` (the warm start's penalties
        use them; the softmax reads :meth:`gate_logits` of the head's)."""
        bound: torch.Tensor = self.correction_km  # type: ignore[assignment]
        h = self.encoder(maps, state)
        correction = bounded_correction(
            self.correction_head(h), priors_km, bound, self.config.correction_speed_kmh
        )
        return self.gate_head(h), correction

    def parts(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gate weights [B, P], correction [B, 2] km)``."""
        logits, correction = self.logits_and_correction(maps, state, priors_km)
        return torch.softmax(self.gate_logits(logits, state), dim=-1), correction

    def move(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """``[B, 2]`` the deterministic hourly move (right, forward) km."""
        weights, correction = self.parts(maps, state, priors_km)
        return blend_priors(weights, priors_km) + correction

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The move of packed observations (:func:`pack_obs`)."""
        return self.move(*unpack_obs(obs, self.config))

    def distribution(self, obs: torch.Tensor) -> Normal:
        """The policy's diagonal Gaussian over moves for packed observations."""
        mean = self.mean(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean))

    def forward(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """The deterministic move (what the service runs)."""
        return self.move(maps, state, priors_km)


class GatedCritic(nn.Module):
    """State-value head on its own encoder, over packed observations."""

    def __init__(self, config: GatedConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        self.value_head = nn.Linear(self.encoder.out_dim, 1)
        nn.init.orthogonal_(self.value_head.weight, gain=1.0)
        nn.init.zeros_(self.value_head.bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B]`` value estimates."""
        maps, state, _ = unpack_obs(obs, self.config)
        out: torch.Tensor = self.value_head(self.encoder(maps, state)).squeeze(-1)
        return out


class GatedActorCritic(nn.Module):
    """CNN-PPO with the state input: a :class:`GatedActor` and a :class:`GatedCritic`."""

    def __init__(self, config: GatedConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = GatedActor(config)
        self.critic = GatedCritic(config)

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B]`` state values."""
        out: torch.Tensor = self.critic(obs)
        return out

    def get_action_and_value(
        self, obs: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(action [B, 2], log_prob [B], entropy [B], value [B])`` as ActorCritic's."""
        dist = self.actor.distribution(obs)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(obs)

    def warm_start(self, actor: GatedActor) -> None:
        """Copy a supervised actor in; the critic's encoder starts from its encoder."""
        self.actor.load_state_dict(actor.state_dict())
        self.critic.encoder.load_state_dict(actor.encoder.state_dict())


def save_gated_actor(path: Path, actor: GatedActor, extra: dict[str, Any] | None = None) -> None:
    """Write a gated actor's weights, its :class:`GatedConfig` and ``extra`` metadata."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"gated": actor.config.to_dict(), "state_dict": actor.state_dict(), "extra": extra or {}},
        path,
    )


def load_gated_actor(path: Path) -> tuple[GatedActor, dict[str, Any]]:
    """Inverse of :func:`save_gated_actor`: ``(actor in eval mode, extra)``."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    actor = GatedActor(GatedConfig.from_dict(blob["gated"]))
    actor.load_state_dict(blob["state_dict"])
    actor.eval()
    return actor, dict(blob["extra"])
