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
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from service.core.model_card import EnsembleMember, EnsembleSpec, sha256_file
from training.model.networks import GatedActor, GatedConfig, load_gated_actor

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
        moves = self.member_moves(maps, state, priors_km)
        if self.combine == "mean":
            return moves.mean(dim=0)
        ordered = sorted_members(list(moves.unbind(0)))
        k = len(ordered)
        return 0.5 * (ordered[(k - 1) // 2] + ordered[k // 2])

    def forward(
        self, maps: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """The deterministic move (what the service runs)."""
        return self.move(maps, state, priors_km)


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
