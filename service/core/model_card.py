"""The JSON sidecar written next to every exported model, and its reader.

The sidecar is the contract between training and the service: the feature configuration the
service rebuilds states with, the action units, the ONNX tensor names, the hash that ties it to its
ONNX file, and the metrics of the evaluation that produced it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.core.features import FeatureConfig
from service.core.uncertainty import RadiusCalibration


class ActionSpec(BaseModel):
    """What the ONNX output means."""

    model_config = ConfigDict(extra="forbid")

    units: str = "km"
    """Units of the two action components."""
    components: tuple[str, str] = ("right", "forward")
    """Axes of the action in the window's frame (see ``features.frame``)."""
    scale_km: float = Field(gt=0)
    """The actor's tanh-bounded mean is multiplied by this inside the graph."""


class TrafficMapRef(BaseModel):
    """The regional traffic map shipped beside a model (:mod:`service.core.traffic_map`)."""

    model_config = ConfigDict(extra="forbid")

    file: str
    """File name in the ONNX file's folder, e.g. ``cnn_ppo_actor.traffic.npz``."""
    sha256: str
    """sha256 of the file's bytes: the service refuses a map that does not match."""
    content_sha256: str
    """The map's own content hash (:attr:`TrafficMap.content_sha256`)."""
    channels: list[str]
    """Patch channels in the order the model takes them."""
    grid_n: int = Field(ge=1)
    """Patch side in cells."""
    span_km: float = Field(gt=0)
    """Patch half-width in km."""
    cells: int = Field(ge=0)
    """Occupied 1 km cells (coverage, for the report)."""


class StateColumn(BaseModel):
    """One column of the actor's state input: the quantity in ``units`` divided by ``scale``."""

    model_config = ConfigDict(extra="forbid")

    name: str
    units: str
    scale: float


class StateInputSpec(BaseModel):
    """The state vector and priors inputs of a gated actor (:mod:`service.core.state`)."""

    model_config = ConfigDict(extra="forbid")

    state_name: str = "state"
    """ONNX input ``[B, len(columns)]`` float32: the state vector and the forecast-step one-hot."""
    columns: list[StateColumn]
    """The state input's columns, in order."""
    priors_name: str = "priors_km"
    """ONNX input ``[B, len(priors), 2]`` float32: (right, forward) km of each prior's hourly
    move in the rolled window's frame."""
    priors: list[str]
    """The priors, in order (constant velocity, dead reckoning, stay-put)."""
    fine_step_s: int
    """Spacing of the fine track the state is computed from (s)."""
    fine_points: int
    """Points of the fine track (10 h and the origin)."""
    unused: list[str] = Field(default_factory=list)
    """Columns the network does not read (held at zero inside the graph; chosen by validation,
    ``training.commands.train.UNUSED_INPUTS``): the service still computes and feeds them."""


class EnsembleMember(BaseModel):
    """One member of a seed ensemble: the run folder it was exported from."""

    model_config = ConfigDict(extra="forbid")

    run: str
    """The member's ``vts train`` run folder, as given to ``vts export``."""
    seed: int | None = None
    """The seed it was trained with."""
    checkpoint: str = "actor.pt"
    """The checkpoint file in the run folder."""
    train_log_sha256: str | None = None
    """sha256 of the run's ``train_log.json`` (ties the member to its training record)."""
    delta_km: float | None = None
    """The member's reward threshold (its warm start's mean 1 h error on the fit windows)."""


class EnsembleSpec(BaseModel):
    """A graph that is a seed ensemble: its members' moves combined inside the one graph."""

    model_config = ConfigDict(extra="forbid")

    combine: str
    """How the members' outputs are combined (the mean of their moves)."""
    members: list[EnsembleMember] = Field(min_length=1)
    """The members, in the graph's order."""
    source: str | None = None
    """The ensemble's own run folder (``vts train --ensemble K``); None: members given one by
    one (``vts export --run A --run B ...``)."""


class ModelCard(BaseModel):
    """Everything the service needs to know about one exported actor."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    name: str = "cnn-ppo"
    version: str
    onnx_file: str
    onnx_sha256: str
    opset: int
    input_name: str = "features"
    output_name: str = "action_km"
    features: dict[str, Any]
    action: ActionSpec
    delta_km: float | None = None
    """Reward threshold: the supervised CNN's mean 1 h distance error on the training set."""
    dataset_manifest_hash: str | None = None
    metrics: dict[str, Any] = Field(default_factory=dict)
    code_revision: str | None = None
    created_at: str | None = None
    training: dict[str, Any] = Field(default_factory=dict)
    state_input: StateInputSpec | None = None
    """The state vector and priors inputs; None: a model that reads the rasters only."""
    traffic_map: TrafficMapRef | None = None
    """The regional traffic map the model takes patches of; None: a model without map input."""
    calibration: RadiusCalibration | None = None
    """The conformal ``radius90_km`` table (:mod:`service.core.uncertainty`). Optional: a sidecar
    without it still loads, and every forecast then gets the conservative 30 kn bound."""
    ensemble: EnsembleSpec | None = None
    """The members of a seed-ensemble graph; None: a single actor. Optional: the service serves an
    ensemble as it serves one actor (same inputs and output).
    Left out of the saved JSON when None, so a single actor's sidecar keeps its keys."""

    @property
    def feature_config(self) -> FeatureConfig:
        """The feature configuration as the dataclass the feature code takes."""
        return FeatureConfig.from_dict(self.features)

    def save(self, path: Path) -> None:
        """Write the sidecar as indented JSON."""
        exclude = {"ensemble"} if self.ensemble is None else None
        path.write_text(json.dumps(self.model_dump(mode="json", exclude=exclude), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> ModelCard:
        """Read and validate a sidecar."""
        return cls.model_validate_json(path.read_text())


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def sidecar_path(onnx_path: Path) -> Path:
    """``models/x.onnx`` -> ``models/x.json``."""
    return onnx_path.with_suffix(".json")
