"""The exported CNN-PPO actor under ONNX Runtime, as a policy the rollout can call.

``OnnxPolicy(path)`` reads the model's JSON sidecar (``models/x.onnx`` -> ``models/x.json``),
refuses an ONNX file whose sha256 differs from the one the sidecar records, and checks that the
graph's input and output names and shapes agree with the sidecar's feature configuration. Calling
it maps states ``[B, C, N, N]`` float32 to deterministic actions ``[B, 2]`` float32 (km, in the
window's frame), one ONNX Runtime call per batch. The service and ``vts evaluate`` both score the
shipped model through this class, so the two can never disagree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from service.core.features import FeatureConfig
from service.core.model_card import ModelCard, StateInputSpec, sha256_file, sidecar_path
from service.core.state import INPUT_NAMES, PRIOR_NAMES, input_spec
from service.core.traffic_map import CHANNELS, TrafficMap, TrafficMapError
from service.errors import ModelError

#: The only execution provider the service uses (one worker per process, scaled by replicas).
EXECUTION_PROVIDER = "CPUExecutionProvider"
#: Calls of at least this many vessels run on the batch session (``batch_threads``).
BATCH_MIN_VESSELS = 64


def _dim_matches(dim: Any, expected: int) -> bool:
    """True when an ONNX dimension is symbolic (dynamic) or equals ``expected``."""
    return not isinstance(dim, int) or dim == expected


def _map_channels(session: ort.InferenceSession, card: ModelCard, config: FeatureConfig) -> int:
    """Traffic-map channels the graph reads after the rasters: those the sidecar's map names when
    the graph's input has that many more channels than the rasters (a model trained with
    ``vts train --traffic-map``), else 0 (no map, or a map the graph does not read)."""
    ref = card.traffic_map
    inputs = {i.name: i for i in session.get_inputs()}
    if ref is None or card.input_name not in inputs:
        return 0
    shape = list(inputs[card.input_name].shape)
    extra = len(ref.channels)
    if len(shape) != 4 or shape[1] != config.channels + extra:
        return 0
    if ref.grid_n != config.grid_n:
        raise ModelError(
            f"the graph reads {extra} traffic-map channels but the sidecar's map patches are "
            f"{ref.grid_n} x {ref.grid_n}, the rasters {config.grid_n} x {config.grid_n}"
        )
    return extra


class OnnxPolicy:
    """A deterministic policy backed by an ONNX Runtime session on the CPU.

    Attributes:
        card: the validated sidecar of the model.
        feature_config: the feature configuration the states must be built with.
        version: the model version served (``card.version``).
        model_path: the ONNX file loaded.
        traffic_map: the regional traffic map the sidecar names (verified like the ONNX file),
            or None for a model without map input.
        state_input: the sidecar's state and priors inputs (a gated actor, called through
            :meth:`act`), or None for a rasters-only actor (called directly).
    """

    card: ModelCard
    feature_config: FeatureConfig
    version: str
    model_path: Path
    traffic_map: TrafficMap | None
    state_input: StateInputSpec | None

    def __init__(self, model_path: Path, *, threads: int = 1, batch_threads: int = 1) -> None:
        """Load ``model_path`` and its sidecar; ``threads`` is ONNX Runtime's intra-op threads,
        ``batch_threads`` those of a second session for calls of :data:`BATCH_MIN_VESSELS` or
        more vessels (a console's whole-picture batch, where the machine's other cores are idle;
        single forecasts keep the one-thread session and never wait on a thread pool).

        Raises:
            ModelError: the ONNX file or its sidecar is missing or unreadable, the file's sha256
                differs from the sidecar's, or the graph's I/O disagree with the sidecar.
        """
        model_path = Path(model_path)
        if threads < 1 or batch_threads < 1:
            raise ModelError(f"threads must be at least 1, got {threads} / {batch_threads}")
        if not model_path.is_file():
            raise ModelError(f"model file not found: {model_path}")
        card_path = sidecar_path(model_path)
        if not card_path.is_file():
            raise ModelError(f"model sidecar not found: {card_path}")
        try:
            card = ModelCard.load(card_path)
            feature_config = card.feature_config
        except (ValueError, AssertionError, TypeError) as exc:
            raise ModelError(f"invalid model sidecar {card_path}: {exc}") from exc
        digest = sha256_file(model_path)
        if digest != card.onnx_sha256:
            raise ModelError(
                f"{model_path} has sha256 {digest} but its sidecar {card_path} records "
                f"{card.onnx_sha256}: the model and its sidecar do not belong together"
            )
        session = _session(model_path, threads)
        selection = self._check_io(session, card, feature_config)
        self._batch_session = (
            _session(model_path, batch_threads, spin=False) if batch_threads > threads else session
        )
        self.traffic_map = self._load_traffic_map(model_path, card)
        self._session = session
        self._input_name = card.input_name
        self._output_names = [card.output_name]
        self.map_channels = _map_channels(session, card, feature_config)
        """Traffic-map channels the graph reads after the rasters (``vts train --traffic-map``;
        0: none, the rollout passes no patches)."""
        self._input_shape = (
            feature_config.channels + self.map_channels,
            feature_config.grid_n,
            feature_config.grid_n,
        )
        self.card = card
        self.feature_config = feature_config
        self.state_input = card.state_input
        self._state_index, self._prior_index = selection
        """Where the sidecar's state columns and priors sit in the service's (None: all, in
        order): a model exported by an earlier version reads the subset it names."""
        self.version = card.version
        self.model_path = model_path

    @staticmethod
    def _load_traffic_map(model_path: Path, card: ModelCard) -> TrafficMap | None:
        """The sidecar's traffic map, checked against its sha256; None when it names none."""
        ref = card.traffic_map
        if ref is None:
            return None
        path = model_path.parent / ref.file
        if not path.is_file():
            raise ModelError(f"traffic map not found: {path} (named by {sidecar_path(model_path)})")
        digest = sha256_file(path)
        if digest != ref.sha256:
            raise ModelError(
                f"{path} has sha256 {digest} but the sidecar records {ref.sha256}: the traffic "
                "map and the model do not belong together"
            )
        unknown = sorted(set(ref.channels) - set(CHANNELS))
        if unknown:
            raise ModelError(f"sidecar names unknown traffic-map channels {unknown}")
        try:
            tmap = TrafficMap.load(path)
        except TrafficMapError as exc:
            raise ModelError(str(exc)) from exc
        if tmap.content_sha256 != ref.content_sha256:
            raise ModelError(
                f"{path} holds map {tmap.content_sha256}, the sidecar records {ref.content_sha256}"
            )
        return tmap

    def map_patches(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, heading: npt.ArrayLike
    ) -> npt.NDArray[np.float32] | None:
        """``[B, C, N, N]`` traffic-map patches as the sidecar describes them; None without a map.

        ``heading`` is each window's forward axis (``FeatureBatch.heading``); the channels are the
        sidecar's ``traffic_map.channels`` in its order, zero outside the map's coverage.
        """
        ref = self.card.traffic_map
        if self.traffic_map is None or ref is None:
            return None
        patches = self.traffic_map.patch(
            lat_deg, lon_deg, heading, grid_n=ref.grid_n, span_km=ref.span_km
        )
        if list(ref.channels) == list(CHANNELS):
            return patches
        index = [CHANNELS.index(name) for name in ref.channels]
        return np.ascontiguousarray(patches[:, index])

    @staticmethod
    def _check_io(
        session: ort.InferenceSession, card: ModelCard, config: FeatureConfig
    ) -> tuple[npt.NDArray[np.int64] | None, npt.NDArray[np.int64] | None]:
        """Raise ModelError unless the graph's tensors match the sidecar's names and shapes;
        the sidecar's :func:`_input_selection` ((None, None) for a rasters-only actor)."""
        inputs = {i.name: i for i in session.get_inputs()}
        outputs = {o.name: o for o in session.get_outputs()}
        if card.input_name not in inputs:
            raise ModelError(
                f"model has inputs {sorted(inputs)}, sidecar expects {card.input_name!r}"
            )
        if card.output_name not in outputs:
            raise ModelError(
                f"model has outputs {sorted(outputs)}, sidecar expects {card.output_name!r}"
            )
        shape_in = list(inputs[card.input_name].shape)
        extra = _map_channels(session, card, config)
        want_in = [config.channels + extra, config.grid_n, config.grid_n]
        if len(shape_in) != 4 or not all(
            _dim_matches(d, w) for d, w in zip(shape_in[1:], want_in, strict=True)
        ):
            raise ModelError(f"model input shape {shape_in} does not match [B, {want_in}]")
        shape_out = list(outputs[card.output_name].shape)
        if len(shape_out) != 2 or not _dim_matches(shape_out[1], 2):
            raise ModelError(f"model output shape {shape_out} is not [B, 2]")
        spec = card.state_input
        if spec is None:
            return None, None
        selection = _input_selection(spec)  # refuses what this service does not compute
        want = {
            spec.state_name: [len(spec.columns)],
            spec.priors_name: [len(spec.priors), 2],
        }
        for name, dims in want.items():
            if name not in inputs:
                raise ModelError(f"model has inputs {sorted(inputs)}, sidecar expects {name!r}")
            shape = list(inputs[name].shape)
            if len(shape) != len(dims) + 1 or not all(
                _dim_matches(d, w) for d, w in zip(shape[1:], dims, strict=True)
            ):
                raise ModelError(f"model input {name!r} has shape {shape}, not [B, {dims}]")
        return selection

    @property
    def history_steps(self) -> int:
        """Hourly displacements one state holds (the model needs this many hours of track)."""
        return self.feature_config.history_steps

    def __call__(self, maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Deterministic actions ``[B, 2]`` (km, window frame) for states ``[B, C, N, N]``
        (a rasters-only actor; a gated one is called through :meth:`act`)."""
        if self.state_input is not None:
            raise ValueError(f"{self!r} needs the state and priors inputs; call act()")
        x = np.ascontiguousarray(maps, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != self._input_shape:
            raise ValueError(
                f"states must be [B, {', '.join(map(str, self._input_shape))}], got {x.shape}"
            )
        if x.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.float32)
        (out,) = self._for(x.shape[0]).run(self._output_names, {self._input_name: x})
        return np.asarray(out, dtype=np.float32)

    def act(
        self,
        maps: npt.NDArray[np.float32],
        state: npt.NDArray[np.float32],
        priors_km: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        """Hourly moves ``[B, 2]`` (km, window frame) of a gated actor for rasters ``[B, C, N,
        N]``, state vectors ``[B, D]`` and priors ``[B, P, 2]`` (the sidecar's ``state_input``)."""
        spec = self.state_input
        if spec is None:
            raise ValueError(f"{self!r} reads the rasters only; call it with the maps")
        x = np.ascontiguousarray(maps, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != self._input_shape:
            raise ValueError(
                f"states must be [B, {', '.join(map(str, self._input_shape))}], got {x.shape}"
            )
        s = np.ascontiguousarray(state, dtype=np.float32)
        p = np.ascontiguousarray(priors_km, dtype=np.float32)
        # The service computes every state column and prior it knows; a model exported with
        # fewer (an earlier version's) reads the ones its sidecar names.
        if self._state_index is not None and s.ndim == 2 and s.shape[1] == len(INPUT_NAMES):
            s = np.ascontiguousarray(s[:, self._state_index])
        if self._prior_index is not None and p.ndim == 3 and p.shape[1] == len(PRIOR_NAMES):
            p = np.ascontiguousarray(p[:, self._prior_index])
        if s.shape != (x.shape[0], len(spec.columns)) or p.shape != (
            x.shape[0],
            len(spec.priors),
            2,
        ):
            raise ValueError(f"state {s.shape} / priors {p.shape} do not match the sidecar")
        if x.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.float32)
        feeds = {self._input_name: x, spec.state_name: s, spec.priors_name: p}
        (out,) = self._for(x.shape[0]).run(self._output_names, feeds)
        return np.asarray(out, dtype=np.float32)

    def _for(self, vessels: int) -> ort.InferenceSession:
        """The session for a call of ``vessels`` windows."""
        return self._batch_session if vessels >= BATCH_MIN_VESSELS else self._session

    def __repr__(self) -> str:
        return f"OnnxPolicy({str(self.model_path)!r}, version={self.version!r})"


def _input_selection(
    spec: StateInputSpec,
) -> tuple[npt.NDArray[np.int64] | None, npt.NDArray[np.int64] | None]:
    """Where the sidecar's state columns and priors sit in what this service computes
    (:data:`service.core.state.INPUT_NAMES`, :data:`~service.core.state.PRIOR_NAMES`), None for
    each that is exactly the service's. A model exported by an earlier version (three priors,
    no centroid columns) reads the subset it names; a column or prior this service does not
    compute, or one with other units or scale, is refused (ModelError)."""
    known = {c.name: c for c in input_spec().columns}
    names = [c.name for c in spec.columns]
    unknown = [n for n in names if n not in known]
    changed = [
        c.name
        for c in spec.columns
        if c.name in known and (c.units != known[c.name].units or c.scale != known[c.name].scale)
    ]
    if unknown or changed or len(set(names)) != len(names):
        raise ModelError(
            "the model's state columns are not ones this service computes (unknown "
            f"{unknown}, other units or scale {changed}): it was exported by another version; "
            "retrain and export it with this one"
        )
    if any(p not in PRIOR_NAMES for p in spec.priors) or len(set(spec.priors)) != len(spec.priors):
        raise ModelError(
            f"the model blends the priors {list(spec.priors)}, this service computes "
            f"{list(PRIOR_NAMES)}: it was exported by another version; retrain and export it "
            "with this one"
        )
    state = None if names == list(INPUT_NAMES) else np.array([INPUT_NAMES.index(n) for n in names])
    priors = (
        None
        if list(spec.priors) == list(PRIOR_NAMES)
        else np.array([PRIOR_NAMES.index(p) for p in spec.priors])
    )
    return state, priors


def _session(model_path: Path, threads: int, *, spin: bool = True) -> ort.InferenceSession:
    """An ONNX Runtime session of ``model_path`` on ``threads`` intra-op threads (ModelError when
    it cannot load); ``spin=False``: its worker threads sleep between calls instead of spinning,
    so a batch session's pool takes no CPU from ingest and single forecasts while idle."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    if not spin:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(
            str(model_path), sess_options=options, providers=[EXECUTION_PROVIDER]
        )
    except Exception as exc:  # ONNX Runtime raises its own non-exported exception types
        raise ModelError(f"ONNX Runtime cannot load {model_path}: {exc}") from exc
