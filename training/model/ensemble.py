"""A seed ensemble of gated CNN-PPO actors, served as one ONNX graph.

Each member is a full CNN-PPO (:mod:`training.model.gated` warm start, then PPO) trained with its
own seed; the ensemble's move for one hour is, per coordinate, the median of the members' moves
(:class:`EnsembleActor`; ``combine="mean"`` gives their mean, the combination of ensembles
exported before the median). The median is what ships: one member whose gate collapsed to
stay-put (it happens on some validation splits, ``reports/cnn-ppo-cross-region.md``) moves a
3-member median by nothing where the other two agree, and a mean by a third of its error. The
exported graph has the three inputs and the output of a single gated actor (``features``,
``state``, ``priors_km`` -> ``action_km``), so the service loads it as it loads one actor; the
sidecar's ``ensemble`` block (:class:`service.core.model_card.EnsembleSpec`) names the members.

Members come from run folders of ``vts train`` (each with ``actor.pt`` and ``train_log.json``):
a folder of ``vts train --ensemble K`` holds its members in ``member-<i>/``
(:func:`member_runs`), and any list of gated run folders of the same features and state columns
can be combined (``vts export --run A --run B --run C``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from service.core.model_card import EnsembleMember, EnsembleSpec, ModelCard, sha256_file
from training.model.networks import (
    EVIDENCE_SCALE,
    GatedActor,
    GatedConfig,
    blend_priors,
    bounded_correction,
    evidence_logits,
    load_gated_actor,
)

#: Folder name of member ``i`` inside a ``vts train --ensemble K`` run folder.
MEMBER_DIR = "member-{i}"
#: How an ensemble combines its members' moves: key -> what the sidecar says it does.
COMBINES = {
    "median": "median of the members' moves (km, per coordinate, per forecast step)",
    "mean": "mean of the members' moves (km, per forecast step)",
}
#: The combination of ``vts train --ensemble K`` and ``vts export`` unless told otherwise.
DEFAULT_COMBINE = "median"


def combine_key(text: str | None) -> str:
    """The :data:`COMBINES` key of ``text`` (a key, or the description a train log or sidecar
    holds; an ensemble whose log says nothing was a mean, the only combination before the
    median)."""
    if text is None:
        return "mean"
    for key, description in COMBINES.items():
        if text in (key, description):
            return key
    if text.startswith("mean"):  # the first ensembles' description
        return "mean"
    raise SystemExit(f"unknown ensemble combination {text!r}; have {sorted(COMBINES)}")


class EnsembleActor(nn.Module):
    """``K`` gated actors whose deterministic move is the median (or mean) of theirs.

    ``config`` is the first member's :class:`GatedConfig`; all members must take the same
    inputs (raster channels, grid, state width, priors). ``combine``: a :data:`COMBINES` key;
    the median of an even number of moves is the mean of the middle two."""

    def __init__(self, members: Sequence[GatedActor], combine: str = DEFAULT_COMBINE) -> None:
        super().__init__()
        assert members, "an ensemble needs at least one member"
        assert combine in COMBINES, f"unknown combination {combine!r}"
        self.combine = combine
        first = members[0].config
        for m in members[1:]:
            c = m.config
            same = (c.in_channels, c.grid_n, c.state_dim, c.n_priors) == (
                first.in_channels,
                first.grid_n,
                first.state_dim,
                first.n_priors,
            )
            assert same, "ensemble members take different inputs"
        self.members = nn.ModuleList(members)

    @property
    def config(self) -> GatedConfig:
        """The first member's configuration (the inputs every member takes)."""
        first = self.members[0]
        assert isinstance(first, GatedActor)
        return first.config

    def member_moves(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """``[K, B, 2]`` every member's deterministic move (right, forward) km."""
        moves = [m.move(maps, state, priors_km) for m in self.members]  # type: ignore[operator]
        return torch.stack(moves)

    def move(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """``[B, 2]`` the median (or mean) of the members' moves, per coordinate."""
        return combine_moves(self.member_moves(maps, state, priors_km), self.combine)

    def forward(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """The deterministic move (what the service runs)."""
        return self.move(maps, state, priors_km)


def combine_moves(moves: torch.Tensor, combine: str) -> torch.Tensor:
    """``[B, 2]`` the :data:`COMBINES` combination of ``[K, B, 2]`` members' moves, per
    coordinate; the median of an even number is the mean of the middle two."""
    if combine == "mean":
        return moves.mean(dim=0)
    ordered = sorted_members(list(moves.unbind(0)))
    k = len(ordered)
    return 0.5 * (ordered[(k - 1) // 2] + ordered[k // 2])


#: The linear layers of a gated actor, by the short name :class:`FusedEnsemble` stacks them
#: under (``<name>_w``, ``<name>_b``).
LINEAR_LAYERS: dict[str, Callable[[GatedActor], nn.Linear]] = {
    "fc": lambda m: m.encoder.backbone.fc[0],  # type: ignore[dict-item]
    "s1": lambda m: m.encoder.state_mlp[0],  # type: ignore[dict-item]
    "s2": lambda m: m.encoder.state_mlp[2],  # type: ignore[dict-item]
    "fuse": lambda m: m.encoder.fuse[0],  # type: ignore[dict-item]
    "gate": lambda m: m.gate_head,
    "corr": lambda m: m.correction_head,
}


class FusedEnsemble(nn.Module):
    """The same ensemble as :class:`EnsembleActor`, with its members' layers stacked into one
    layer each: what the exported graph runs.

    The members' first convolutions become one convolution with ``K`` times the channels (they
    read the same rasters), the second a grouped convolution (``groups=K``), and every linear
    layer one batched matrix product over a leading member axis. The arithmetic is each
    member's, in fewer and larger ONNX nodes: ONNX Runtime spends less per call on a handful of
    big kernels than on ``K`` copies of small ones (``python benchmarks/bench_fused_ensemble.py``,
    ``reports/fused-ensemble.md``). Parameter names (``c1.weight``, ``fc_w`` ...) are what
    :func:`load_onnx_members` reads back (:meth:`members`). Inference only: no dropout."""

    def __init__(self, members: Sequence[GatedActor], combine: str = DEFAULT_COMBINE) -> None:
        super().__init__()
        assert members, "an ensemble needs at least one member"
        assert combine in COMBINES, f"unknown combination {combine!r}"
        self.combine = combine
        self.config = members[0].config
        self.k = len(members)
        assert self.can_fuse(members), "fused members must share one configuration"
        enc = [m.encoder for m in members]
        first = enc[0]
        c1, c2 = first.backbone.convs[0], first.backbone.convs[2]
        assert isinstance(c1, nn.Conv2d) and isinstance(c2, nn.Conv2d)
        k = self.k
        self.c1 = nn.Conv2d(
            c1.in_channels, k * c1.out_channels, c1.kernel_size, c1.stride, c1.padding
        )  # fmt: skip
        self.c2 = nn.Conv2d(
            k * c2.in_channels, k * c2.out_channels, c2.kernel_size, c2.stride, groups=k
        )  # fmt: skip

        def stack(get: Any) -> nn.Parameter:
            return nn.Parameter(torch.stack([get(m).detach().clone() for m in members]))

        with torch.no_grad():
            self.c1.weight.copy_(torch.cat([e.backbone.convs[0].weight for e in enc]))
            self.c1.bias.copy_(torch.cat([e.backbone.convs[0].bias for e in enc]))  # type: ignore[union-attr]
            self.c2.weight.copy_(torch.cat([e.backbone.convs[2].weight for e in enc]))
            self.c2.bias.copy_(torch.cat([e.backbone.convs[2].bias for e in enc]))  # type: ignore[union-attr]
        # Linear layers as [K, in, out] weights and [K, 1, out] biases (x @ W + b per member).
        for name, layer in LINEAR_LAYERS.items():
            setattr(self, f"{name}_w", stack(lambda m, f=layer: f(m).weight.t()))
            setattr(self, f"{name}_b", stack(lambda m, f=layer: f(m).bias[None, :]))
        for name in ("state_mask", "raster_mask"):
            values = [getattr(e, name) for e in enc]
            assert all(torch.equal(v, values[0]) for v in values), f"members differ in {name}"
            self.register_buffer(name, values[0].detach().clone())
        scales = [e.backbone.input_scale for e in enc]
        assert all(torch.equal(v, scales[0]) for v in scales), "members differ in input_scale"
        self.register_buffer("input_scale", scales[0].detach().clone())
        self.register_buffer("correction_km", members[0].correction_km.detach().clone())
        if self.config.evidence_gate > 0.0:
            # [K, 1, H]: each member's weights as its gate uses them (EVIDENCE_SCALE applied)
            weights = [m.evidence_weight.detach() * EVIDENCE_SCALE for m in members]
            self.evidence_w = nn.Parameter(torch.stack(weights)[:, None, :].clone())
            for name in ("evidence_backtest", "evidence_steps"):
                self.register_buffer(name, getattr(members[0], name).detach().clone())

    def _linear(self, x: torch.Tensor, name: str) -> torch.Tensor:
        w: torch.Tensor = getattr(self, f"{name}_w")
        b: torch.Tensor = getattr(self, f"{name}_b")
        return torch.matmul(x, w) + b

    def member_moves(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """``[K, B, 2]`` every member's deterministic move (right, forward) km."""
        b = maps.shape[0]
        scale: torch.Tensor = self.input_scale  # type: ignore[assignment]
        rmask: torch.Tensor = self.raster_mask  # type: ignore[assignment]
        smask: torch.Tensor = self.state_mask  # type: ignore[assignment]
        h = torch.relu(self.c2(torch.relu(self.c1(maps * rmask * scale))))
        h = h.reshape(b, self.k, -1).transpose(0, 1)  # [K, B, flat]: member k's channels
        h_map = torch.relu(self._linear(h, "fc"))
        h_state = torch.relu(self._linear(torch.relu(self._linear(state * smask, "s1")), "s2"))
        z = torch.relu(self._linear(torch.cat([h_map, h_state], dim=-1), "fuse"))
        bound: torch.Tensor = self.correction_km  # type: ignore[assignment]
        correction = bounded_correction(
            self._linear(z, "corr"), priors_km, bound, self.config.correction_speed_kmh
        )
        logits = self._linear(z, "gate")
        if self.config.evidence_gate > 0.0:
            logits = logits + evidence_logits(
                state * smask,
                self.evidence_backtest,  # type: ignore[arg-type]
                self.evidence_steps,  # type: ignore[arg-type]
                self.evidence_w,
                hold_only=self.config.evidence_hold_only,
                boost_only=self.config.evidence_boost_only,
            )
        weights = torch.softmax(logits, dim=-1)
        return blend_priors(weights, priors_km) + correction

    def move(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """``[B, 2]`` the median (or mean) of the members' moves, per coordinate (what
        :meth:`EnsembleActor.move` gives)."""
        return combine_moves(self.member_moves(maps, state, priors_km), self.combine)

    def forward(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """The deterministic move (what the service runs)."""
        return self.move(maps, state, priors_km)

    @staticmethod
    def can_fuse(members: Sequence[nn.Module]) -> bool:
        """Whether ``members`` stack: gated actors of one configuration (``vts train
        --ensemble K``'s; runs of other sizes combined by ``vts export --run A --run B`` are
        exported side by side)."""
        return all(isinstance(m, GatedActor) for m in members) and all(
            m.config == members[0].config for m in members
        )

    def members(self) -> list[GatedActor]:
        """The ``K`` gated actors this stacks (the inverse of the constructor; ``log_std``, not
        part of the deterministic graph, at the configuration's ``init_log_std``)."""
        out: list[GatedActor] = []
        c1_out = self.c1.out_channels // self.k
        c2_out = self.c2.out_channels // self.k
        for i in range(self.k):
            actor = GatedActor(self.config)
            enc = actor.encoder
            with torch.no_grad():
                conv1, conv2 = enc.backbone.convs[0], enc.backbone.convs[2]
                conv1.weight.copy_(self.c1.weight[i * c1_out : (i + 1) * c1_out])
                conv1.bias.copy_(self.c1.bias[i * c1_out : (i + 1) * c1_out])  # type: ignore[index, union-attr]
                conv2.weight.copy_(self.c2.weight[i * c2_out : (i + 1) * c2_out])
                conv2.bias.copy_(self.c2.bias[i * c2_out : (i + 1) * c2_out])  # type: ignore[index, union-attr]
                for name, get in LINEAR_LAYERS.items():
                    layer = get(actor)
                    layer.weight.copy_(getattr(self, f"{name}_w")[i].t())
                    layer.bias.copy_(getattr(self, f"{name}_b")[i, 0])
                if self.config.evidence_gate > 0.0:
                    actor.evidence_weight.copy_(self.evidence_w[i, 0] / EVIDENCE_SCALE)
            out.append(actor.eval())
        return out


def sorted_members(values: list[torch.Tensor]) -> list[torch.Tensor]:
    """``values`` sorted elementwise (ascending) by an odd-even transposition network of
    ``torch.minimum`` / ``torch.maximum``: exact, and in ONNX a few Min / Max nodes (a ``TopK``
    over the member axis cost about 0.1 ms more per call at batch 1 on 2 cores)."""
    out = list(values)
    for rnd in range(len(out)):
        for i in range(rnd % 2, len(out) - 1, 2):
            lo, hi = torch.minimum(out[i], out[i + 1]), torch.maximum(out[i], out[i + 1])
            out[i], out[i + 1] = lo, hi
    return out


@dataclass
class LoadedMember:
    """One member as read from its run folder."""

    actor: GatedActor
    extra: dict[str, Any]
    """The checkpoint's metadata (``feature_config``, ``delta_km``)."""
    log: dict[str, Any]
    """The member's ``train_log.json``."""
    spec: EnsembleMember
    """Its sidecar entry."""


def member_runs(run: Path) -> list[Path]:
    """The member folders of a ``vts train --ensemble K`` run folder (``member-0`` ...), in
    order; ``[]`` for a single run."""
    log_path = run / "train_log.json"
    if not log_path.is_file():
        return []
    log = json.loads(log_path.read_text())
    block = log.get("ensemble")
    if not block:
        return []
    return [run / name for name in block["members"]]


def load_member(run: Path, checkpoint: str = "actor.pt") -> LoadedMember:
    """The gated actor of one run folder, its log and its sidecar entry."""
    log_path = run / "train_log.json"
    log = json.loads(log_path.read_text())
    if log.get("model") != "gated":
        raise SystemExit(f"vts export: {run} is not a gated run (model {log.get('model')!r})")
    actor, extra = load_gated_actor(run / checkpoint)
    spec = EnsembleMember(
        run=str(run),
        seed=log.get("seed"),
        checkpoint=checkpoint,
        train_log_sha256=sha256_file(log_path),
        delta_km=log.get("delta_km"),
    )
    return LoadedMember(actor, extra, log, spec)


def load_ensemble(
    runs: Sequence[Path], checkpoint: str = "actor.pt", combine: str = DEFAULT_COMBINE
) -> tuple[EnsembleActor, list[LoadedMember]]:
    """The ensemble of the gated actors in ``runs`` (each a member's run folder), combined by
    ``combine`` (a :data:`COMBINES` key).

    Raises:
        SystemExit: the members disagree on features, state columns or map input.
    """
    members = [load_member(r, checkpoint) for r in runs]
    first = members[0]
    for m in members[1:]:
        for key in ("feature_config", "state_names"):
            if m.log.get(key) != first.log.get(key):
                raise SystemExit(
                    f"vts export: {m.spec.run} and {first.spec.run} differ in {key}; an ensemble's "
                    "members must take the same inputs"
                )
        if bool(m.log.get("traffic_map")) or bool(first.log.get("traffic_map")):
            raise SystemExit("vts export: an ensemble of --traffic-map runs is not supported")
    return EnsembleActor([m.actor for m in members], combine), members


def ensemble_spec(
    members: Sequence[LoadedMember], source: str | None = None, combine: str = DEFAULT_COMBINE
) -> EnsembleSpec:
    """The sidecar's ``ensemble`` block."""
    return EnsembleSpec(combine=COMBINES[combine], members=[m.spec for m in members], source=source)


def load_onnx_members(path: Path) -> tuple[list[GatedActor], ModelCard]:
    """The gated actors inside an exported graph (``vts export``'s ``cnn_ppo_actor.onnx`` and
    its sidecar), as trainable torch modules: the members of an ensemble in the graph's order,
    or the one actor of a single model. What ``vts train --init`` fine-tunes from: a clone of
    the repository has the shipped graph, not the run folders it was exported from.

    The network sizes come from the sidecar's ``training.network_config``; every weight from
    the graph's initializers (named after the torch parameters by the export; where the export
    kept one copy of equal tensors, that copy). The buffers (the config's masks and scales) are
    rebuilt from the config and checked against the graph where it kept them; the policy's
    ``log_std`` (PPO's exploration, not part of the deterministic graph) starts at the config's
    ``init_log_std``.

    Raises:
        SystemExit: no sidecar, not a gated model, a traffic-map model, or a weight missing or
            of the wrong shape (a graph this code did not export).
    """
    import onnx
    from onnx import numpy_helper

    from service.core.model_card import sidecar_path

    where = f"vts train --init {path}"
    if not path.is_file() or not sidecar_path(path).is_file():
        raise SystemExit(f"{where}: needs an exported graph and its sidecar ({sidecar_path(path)})")
    try:
        card = ModelCard.load(sidecar_path(path))
    except ValueError as err:  # pydantic's ValidationError, or JSON that does not parse
        raise SystemExit(f"{where}: the sidecar {sidecar_path(path)} is not valid: {err}") from err
    network = card.training.get("network_config")
    if card.state_input is None or not isinstance(network, dict):
        raise SystemExit(f"{where}: not a gated CNN-PPO export (no state input or network_config)")
    if card.traffic_map is not None:
        raise SystemExit(f"{where}: a model with a traffic map cannot be fine-tuned (yet)")
    try:
        config = GatedConfig.from_dict(network)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"{where}: the sidecar's network_config is not valid: {err}") from err
    try:
        graph = onnx.load(str(path)).graph
    except Exception as err:  # protobuf's DecodeError and friends: not an ONNX file
        raise SystemExit(f"{where}: not an ONNX graph ({err})") from err
    weights = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    if "actor.c1.weight" in weights:
        return _fused_members(weights, config, card, where), card
    # an ensemble's members are actor.members.<i>.*, in the graph's order; one actor is actor.*
    indices = {int(n.split(".")[2]) for n in weights if n.startswith("actor.members.")}
    prefixes = [f"actor.members.{i}." for i in sorted(indices)] or ["actor."]
    actors: list[GatedActor] = []
    for prefix in prefixes:
        actor = GatedActor(config)
        _load_graph_weights(actor, weights, prefix, where, shared_copies=True)
        actors.append(actor.eval())
    return actors, card


def _fused_members(
    weights: dict[str, Any], config: GatedConfig, card: ModelCard, where: str
) -> list[GatedActor]:
    """The members of a graph exported from a :class:`FusedEnsemble` (``actor.c1.weight`` ...,
    the export's names of its parameters): the fused module rebuilt from the graph's weights,
    then split (:meth:`FusedEnsemble.members`).

    Raises:
        SystemExit: a weight missing or of the wrong shape.
    """
    k = int(weights["actor.c1.weight"].shape[0]) // config.c1_channels
    if k < 1 or (card.ensemble is not None and len(card.ensemble.members) != k):
        raise SystemExit(f"{where}: the fused graph's {k} members disagree with its sidecar")
    fused = FusedEnsemble([GatedActor(config) for _ in range(k)])
    _load_graph_weights(fused, weights, "actor.", where, shared_copies=False)
    return fused.members()


def _load_graph_weights(
    module: nn.Module, weights: dict[str, Any], prefix: str, where: str, *, shared_copies: bool
) -> None:
    """Load ``module``'s parameters and buffers from a graph's initializers named
    ``prefix + name``. A buffer the export folded away keeps the configuration's value; one the
    graph kept must equal it. ``log_std`` (PPO's exploration) is not in the graph.
    ``shared_copies``: where the export kept one copy of equal tensors (another member's, or
    one of the config's buffers), take it where every copy left agrees.

    Raises:
        SystemExit: a parameter missing or of the wrong shape, or a buffer that differs.
    """
    import numpy as np

    state = module.state_dict()
    params = {name for name, _ in module.named_parameters()}
    for name, value in state.items():
        found = weights.get(prefix + name)
        if found is None and name != "log_std":
            kept = (
                [v for n, v in weights.items() if n.endswith("." + name)] if shared_copies else []
            )
            if kept and all(np.array_equal(v, kept[0]) for v in kept):
                found = kept[0]
            elif name in params or kept:
                raise SystemExit(f"{where}: the graph has no weight {prefix + name}")
        if found is None:
            continue  # log_std, or a buffer the graph folded away: the config's
        if found.shape != tuple(value.shape):
            raise SystemExit(
                f"{where}: weight {prefix + name} has shape {found.shape}, the sidecar's "
                f"network_config gives {tuple(value.shape)}"
            )
        if name not in params and not np.allclose(found, value.numpy()):
            raise SystemExit(f"{where}: {prefix + name} is not the sidecar's network_config's")
        state[name] = torch.from_numpy(found.copy())
    module.load_state_dict(state)
