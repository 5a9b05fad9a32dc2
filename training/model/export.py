"""Export of the trained actor to ONNX with its :class:`service.core.model_card.ModelCard` sidecar.

The graph is :class:`DeterministicActor`: the actor's input scaling, C1/C2/F1 backbone and the
tanh-bounded mean times ``scale_km`` (the Gaussian's spread is for training only). Input
``features`` ``[batch, C, N, N]`` float32, output ``action_km`` ``[batch, 2]`` float32 (right,
forward km in the window's frame, a correction to the feature prior), batch dimension dynamic. The
graph is checked with :func:`onnx.checker.check_model` and compared with PyTorch under ONNX Runtime
on random valid states before the sidecar is written.
"""

from __future__ import annotations

import datetime as dt
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import onnx
import onnxruntime as ort
import torch
from torch import nn

from service.core.ais import MAX_HORIZON_H
from service.core.features import FeatureConfig, build_features
from service.core.geodesy import from_local_km
from service.core.model_card import (
    ActionSpec,
    EnsembleSpec,
    ModelCard,
    TrafficMapRef,
    sha256_file,
    sidecar_path,
)
from service.core.state import (
    FINE_PER_HOUR,
    FINE_POINTS,
    INPUT_NAMES,
    STATE_COLUMNS,
    STEP_NAMES,
    input_spec,
    priors_in_frame,
    state_vector,
)
from service.errors import ModelError
from training.model.networks import Actor, GatedActor
from training.provenance import code_revision

if TYPE_CHECKING:
    from training.model.ensemble import EnsembleActor, FusedEnsemble

#: ONNX operator set of the exported graph.
OPSET = 17
INPUT_NAME = "features"
OUTPUT_NAME = "action_km"


class DeterministicActor(nn.Module):
    """The served policy: states ``[B, C, N, N]`` -> deterministic actions ``[B, 2]`` km."""

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``tanh(mean head) * scale_km`` of the scaled input."""
        out: torch.Tensor = self.actor.mean(features)
        return out


def random_valid_states(
    config: FeatureConfig, count: int, seed: int = 0
) -> npt.NDArray[np.float32]:
    """``[count, C, N, N]`` states of random tracks (speeds 0-30 kn, turns of any size)."""
    rng = np.random.default_rng(seed)
    lat, lon = random_tracks(rng, count, config.history_steps, config.max_step_km, turn_sd=0.4)
    return build_features(lat, lon, config).maps


def random_tracks(
    rng: np.random.Generator,
    count: int,
    moves: int,
    max_move_km: float,
    *,
    turn_sd: float,
    rest_share: float | None = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``[count, moves + 1]`` random tracks anywhere within 60 deg of the equator: each a speed
    up to ``max_move_km`` per move (``rest_share`` of them at rest), a random course wandering by
    ``turn_sd`` rad per move, each move scaled by 0.5-1.2."""
    speed = rng.uniform(0.0, max_move_km, (count, 1))
    if rest_share is not None:
        speed = speed * (rng.random((count, 1)) > rest_share)
    course = rng.uniform(-np.pi, np.pi, (count, 1)) + np.cumsum(
        rng.normal(0.0, turn_sd, (count, moves)), axis=1
    )
    east = speed * np.sin(course) * rng.uniform(0.5, 1.2, (count, moves))
    north = speed * np.cos(course) * rng.uniform(0.5, 1.2, (count, moves))
    lat = np.empty((count, moves + 1))
    lon = np.empty((count, moves + 1))
    lat[:, 0] = rng.uniform(-60.0, 60.0, count)
    lon[:, 0] = rng.uniform(-180.0, 180.0, count)
    for k in range(moves):
        lat[:, k + 1], lon[:, k + 1] = from_local_km(lat[:, k], lon[:, k], east[:, k], north[:, k])
    return lat, lon


def onnx_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU ONNX Runtime session with ``threads`` intra-op threads (the service's settings)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def export_onnx(actor: Actor, path: Path, *, opset: int = OPSET) -> None:
    """Write ``actor``'s deterministic policy to ``path`` and check the graph."""
    module = DeterministicActor(actor).eval()
    cfg = actor.config
    dummy = torch.zeros(2, cfg.in_channels, cfg.grid_n, cfg.grid_n)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module,
            (dummy,),
            str(path),
            dynamo=False,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=opset,
            do_constant_folding=True,
        )
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)


def max_abs_difference(actor: Actor, path: Path, states: npt.NDArray[np.float32]) -> float:
    """Largest |ONNX Runtime - PyTorch| action component over ``states``, km."""
    with torch.no_grad():
        expected = actor.eval().mean(torch.from_numpy(states)).numpy()
    (got,) = onnx_session(path).run([OUTPUT_NAME], {INPUT_NAME: states})
    return float(np.max(np.abs(np.asarray(got) - expected)))


def export_actor(
    actor: Actor,
    onnx_path: Path,
    *,
    feature_config: FeatureConfig,
    delta_km: float | None,
    dataset_manifest_hash: str | None,
    training: dict[str, Any],
    metrics: dict[str, Any],
    tolerance_km: float = 1e-4,
) -> ModelCard:
    """Export ``actor`` to ``onnx_path``, verify it, and write its sidecar; returns the sidecar.

    ``tolerance_km`` (10 cm) leaves room for float32 rounding in the straightness keep factor
    (sums over every cell of ten maps, raised to straightness_power = 8: about 4e-5 km seen);
    an export error is orders of magnitude larger.

    Raises:
        ModelError: ONNX Runtime disagrees with PyTorch by more than ``tolerance_km``.
    """
    assert actor.config.grid_n == feature_config.grid_n, "actor and features disagree on grid_n"
    assert actor.config.in_channels == feature_config.channels, "actor and features disagree on C"
    export_onnx(actor, onnx_path)
    states = random_valid_states(feature_config, 64)
    diff = max_abs_difference(actor, onnx_path, states)
    if diff > tolerance_km:
        raise ModelError(f"ONNX Runtime differs from PyTorch by {diff:.3g} km > {tolerance_km}")
    return _write_card(
        onnx_path,
        feature_config=feature_config,
        action=ActionSpec(scale_km=float(actor.config.scale_km)),
        delta_km=delta_km,
        dataset_manifest_hash=dataset_manifest_hash,
        metrics={**metrics, "onnx_vs_torch_max_abs_km": diff},
        training=training,
    )


def _write_card(onnx_path: Path, *, feature_config: FeatureConfig, **fields: Any) -> ModelCard:
    """The sidecar of an exported ONNX file, saved beside it: version (today's date and the
    file's sha256), opset, I/O names, features and provenance, plus the export's own ``fields``."""
    digest = sha256_file(onnx_path)
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    card = ModelCard(
        version=f"cnn-ppo-{now:%Y%m%d}-{digest[:8]}",
        onnx_file=onnx_path.name,
        onnx_sha256=digest,
        opset=OPSET,
        input_name=INPUT_NAME,
        output_name=OUTPUT_NAME,
        features=feature_config.to_dict(),
        code_revision=code_revision(),
        created_at=now.isoformat().replace("+00:00", "Z"),
        **fields,
    )
    card.save(sidecar_path(onnx_path))
    return card


#: ONNX inputs of the gated actor beside ``features``.
STATE_INPUT_NAME = "state"
PRIORS_INPUT_NAME = "priors_km"


class DeterministicGatedActor(nn.Module):
    """The served gated policy: (rasters, state, priors) -> the hourly move ``[B, 2]`` km of one
    gated actor, or the mean of a seed ensemble's
    (:class:`training.model.ensemble.EnsembleActor`)."""

    def __init__(self, actor: GatedActor | EnsembleActor | FusedEnsemble) -> None:
        super().__init__()
        self.actor = actor

    def forward(
        self, features: torch.Tensor, state: torch.Tensor, priors_km: torch.Tensor
    ) -> torch.Tensor:
        """Gate-weighted priors plus the bounded correction."""
        out: torch.Tensor = self.actor.move(features, state, priors_km)
        return out


def random_valid_inputs(
    config: FeatureConfig, count: int, seed: int = 0
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``(maps, state, priors)`` of random 10 h fine tracks (0-30 kn, turns, stops), each at a
    random forecast step: the inputs the service builds."""
    rng = np.random.default_rng(seed)
    lat, lon = random_tracks(
        rng,
        count,
        FINE_POINTS - 1,
        config.max_step_km / FINE_PER_HOUR,
        turn_sd=0.1,
        rest_share=0.2,  # some at rest
    )
    batch = build_features(lat[:, ::FINE_PER_HOUR], lon[:, ::FINE_PER_HOUR], config)
    sog = np.where(rng.random(count) < 0.5, rng.uniform(0, 30, count), np.nan)
    cog = rng.uniform(0, 360, count)
    states = state_vector(lat, lon, sog, cog, batch.heading)
    step = rng.integers(0, MAX_HORIZON_H, count)
    state = np.concatenate(
        [states.values, np.eye(MAX_HORIZON_H, dtype=np.float32)[step]], axis=1
    ).astype(np.float32)
    return batch.maps, state, priors_in_frame(states, batch.heading)


def export_gated_onnx(
    actor: GatedActor | EnsembleActor, path: Path, *, opset: int = OPSET, fuse: bool = True
) -> None:
    """Write the gated actor's (or ensemble's) deterministic policy to ``path``, check the graph.

    An ensemble is written as its :class:`training.model.ensemble.FusedEnsemble` (the members'
    layers stacked, the same arithmetic in fewer nodes: ``reports/fused-ensemble.md``);
    ``fuse=False``, or members of different sizes, write the members side by side (the graph
    of exports before 2026-12-17)."""
    from training.model.ensemble import EnsembleActor, FusedEnsemble

    served: GatedActor | EnsembleActor | FusedEnsemble = actor
    if fuse and isinstance(actor, EnsembleActor) and FusedEnsemble.can_fuse(actor.members):
        members = [m for m in actor.members if isinstance(m, GatedActor)]
        served = FusedEnsemble(members, actor.combine).eval()
    module = DeterministicGatedActor(served).eval()
    cfg = actor.config
    dummy = (
        torch.zeros(2, cfg.in_channels, cfg.grid_n, cfg.grid_n),
        torch.zeros(2, cfg.state_dim),
        torch.zeros(2, cfg.n_priors, 2),
    )
    names = [INPUT_NAME, STATE_INPUT_NAME, PRIORS_INPUT_NAME]
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            dummy,
            str(path),
            dynamo=False,
            input_names=names,
            output_names=[OUTPUT_NAME],
            dynamic_axes={**{n: {0: "batch"} for n in names}, OUTPUT_NAME: {0: "batch"}},
            opset_version=opset,
            do_constant_folding=True,
        )
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)


def gated_onnx_outputs(
    path: Path,
    maps: npt.NDArray[np.float32],
    state: npt.NDArray[np.float32],
    priors: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]:
    """ONNX Runtime's moves for the gated graph at ``path``."""
    feeds = {INPUT_NAME: maps, STATE_INPUT_NAME: state, PRIORS_INPUT_NAME: priors}
    (got,) = onnx_session(path).run([OUTPUT_NAME], feeds)
    return np.asarray(got, np.float32)


def unused_inputs(actor: GatedActor | EnsembleActor) -> list[str]:
    """State columns no member of ``actor`` reads (held at zero in every member's graph)."""
    from training.model.ensemble import EnsembleActor

    members = list(actor.members) if isinstance(actor, EnsembleActor) else [actor]
    configs = [m.config for m in members if isinstance(m, GatedActor)]
    common = set.intersection(*(set(c.ablate_state) for c in configs))
    return [INPUT_NAMES[i] for i in sorted(common)]


def export_gated_actor(
    actor: GatedActor | EnsembleActor,
    onnx_path: Path,
    *,
    feature_config: FeatureConfig,
    delta_km: float | None,
    dataset_manifest_hash: str | None,
    training: dict[str, Any],
    metrics: dict[str, Any],
    tolerance_km: float = 1e-4,
    traffic_map: TrafficMapRef | None = None,
    ensemble: EnsembleSpec | None = None,
) -> ModelCard:
    """Export a gated actor, verify ONNX Runtime against PyTorch, write its sidecar.

    ``actor`` may be a seed ensemble (:class:`training.model.ensemble.EnsembleActor`): one graph
    whose output is the median (or mean) of the members' moves, checked against the ensemble's
    PyTorch move; ``ensemble`` is then its sidecar entry (the combination and the members).

    ``traffic_map``: the sidecar entry of the map shipped beside the graph
    (:func:`training.data.traffic.ship_traffic_map`) when the actor reads its channels after the
    rasters (``vts train --traffic-map``); the check then feeds random map channels too.

    Raises:
        ModelError: ONNX Runtime disagrees with PyTorch by more than ``tolerance_km``.
    """
    assert feature_config.prior == "none", "the gated actor's output is the move (prior none)"
    assert actor.config.grid_n == feature_config.grid_n, "actor and features disagree on grid_n"
    assert actor.config.state_dim == len(STATE_COLUMNS) + len(STEP_NAMES), "state width differs"
    export_gated_onnx(actor, onnx_path)
    maps, state, priors = random_valid_inputs(feature_config, 64)
    n_map = actor.config.in_channels - feature_config.channels
    assert n_map == (0 if traffic_map is None else len(traffic_map.channels)), "map channels differ"
    if n_map:
        rng = np.random.default_rng(1)
        extra = rng.uniform(-1.0, 1.0, (maps.shape[0], n_map, *maps.shape[2:]))
        extra[rng.random(maps.shape[0]) < 0.25] = 0.0  # some outside the map's coverage
        maps = np.concatenate([maps, extra.astype(np.float32)], axis=1)
    with torch.no_grad():
        expected = actor.eval()(
            torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors)
        ).numpy()
    diff = float(np.max(np.abs(gated_onnx_outputs(onnx_path, maps, state, priors) - expected)))
    if diff > tolerance_km:
        raise ModelError(f"ONNX Runtime differs from PyTorch by {diff:.3g} km > {tolerance_km}")
    return _write_card(
        onnx_path,
        feature_config=feature_config,
        action=ActionSpec(
            units="km", components=("right", "forward"), scale_km=feature_config.max_step_km
        ),
        state_input=input_spec(STATE_INPUT_NAME, PRIORS_INPUT_NAME).model_copy(
            update={"unused": unused_inputs(actor)}
        ),
        traffic_map=traffic_map,
        ensemble=ensemble,
        delta_km=delta_km,
        dataset_manifest_hash=dataset_manifest_hash,
        metrics={**metrics, "onnx_vs_torch_max_abs_km": diff},
        training=training,
    )
