"""The navigation-state feature matrix: rasterised hourly displacement maps (the paper's state).

One map per pair of adjacent hourly positions, ``history_steps`` maps stacked oldest first
(AlphaGo-style). Each map is an N x N raster centred on the earlier position of its pair and
spanning +-``span_km`` (30 kn x 1 h = 55.56 km by default); the cell of the relative position change
holds 1 and every other cell 0 (``encoding="onehot"``, the paper), or the 1 is split bilinearly over
the four nearest cell centres so that sub-cell motion survives (``encoding="bilinear"``).
Moves beyond the raster are clipped onto its edge, never dropped.

Two choices go past the paper, each switchable for the ablations:
- ``frame="motion"`` rotates every displacement into the vessel's own frame (forward = the direction
  of its latest motion), so a learnt policy does not depend on the compass course;
- ``prior="constant_velocity"`` makes the action a correction to the last hour's displacement.

This module is the single implementation: the training code builds its states with it and the
service builds them from the model's sidecar configuration, so the two can never disagree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from service.core.ais import HISTORY_STEPS, MAX_STEP_KM
from service.core.geodesy import FloatArray, to_local_km

Encoding = Literal["onehot", "bilinear"]
Frame = Literal["north", "motion"]
Prior = Literal["none", "constant_velocity"]


@dataclass(frozen=True)
class FeatureConfig:
    """How positions become a feature matrix and an action becomes a displacement."""

    grid_n: int = 32
    """Raster side length in cells (N)."""
    span_km: float = MAX_STEP_KM
    """Half-width of the raster in km: a displacement of +-span_km reaches the edge cell."""
    history_steps: int = HISTORY_STEPS
    """Hourly displacements in the state (the paper: 10, from 11 hourly positions)."""
    encoding: Encoding = "bilinear"
    """``onehot``: the paper's single 1; ``bilinear``: the 1 split over the four nearest cells."""
    frame: Frame = "motion"
    """``north``: east/north axes; ``motion``: axes turned to the vessel's latest motion."""
    prior: Prior = "constant_velocity"
    """``none``: the action is the displacement; ``constant_velocity``: it corrects the last one."""
    heading_steps: int = 1
    """Latest displacements whose sum sets the motion frame's forward direction."""
    min_heading_km: float = 0.5
    """Below this summed displacement the vessel counts as stopped and the frame stays north-up."""
    max_step_km: float = MAX_STEP_KM
    """Bound on one decoded hourly displacement (30 kn x 1 h)."""

    def __post_init__(self) -> None:
        assert self.grid_n >= 2, f"grid_n must be at least 2, got {self.grid_n}"
        assert self.span_km > 0, f"span_km must be positive, got {self.span_km}"
        assert 1 <= self.heading_steps <= self.history_steps, (
            f"heading_steps must be in 1..history_steps, got {self.heading_steps}"
        )
        assert self.encoding in ("onehot", "bilinear"), f"unknown encoding {self.encoding!r}"
        assert self.frame in ("north", "motion"), f"unknown frame {self.frame!r}"
        assert self.prior in ("none", "constant_velocity"), f"unknown prior {self.prior!r}"

    @property
    def channels(self) -> int:
        """Maps in one state (one per hourly displacement)."""
        return self.history_steps

    @property
    def cell_km(self) -> float:
        """Side of one raster cell in km."""
        return 2.0 * self.span_km / self.grid_n

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form, as written into a model's sidecar."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error, missing ones take defaults."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown feature configuration keys: {sorted(unknown)}")
        return cls(**data)


@dataclass(frozen=True)
class FeatureBatch:
    """States for a batch of windows, with what is needed to turn actions back into moves."""

    maps: npt.NDArray[np.float32]
    """``[B, C, N, N]`` rasters; row index grows forward (north), column index right (east)."""
    heading: FloatArray
    """``[B, 2]`` unit (east, north) vector of each window's forward axis."""
    prior_km: FloatArray
    """``[B, 2]`` prior displacement in the window's frame (right, forward) km."""


def _pair(first: FloatArray, second: FloatArray) -> FloatArray:
    """``[..., 2]`` of two equally shaped component arrays (np.stack's result, without its cost)."""
    out = np.empty((*first.shape, 2))
    out[..., 0] = first
    out[..., 1] = second
    return out


def _norm(v: FloatArray, keepdims: bool = False) -> FloatArray:
    """``np.linalg.norm(v, axis=-1)`` of real vectors: the same sum of squares and square root,
    without the generic function's dispatch (hot in the rollout)."""
    squares = v * v
    total = squares.sum(axis=-1, keepdims=True) if keepdims else squares.sum(axis=-1)
    return np.asarray(np.sqrt(total), np.float64)


def displacements_km(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike) -> FloatArray:
    """``[..., S, 2]`` (east, north) km of each hourly move of ``[..., S + 1]`` positions.

    Each move is measured in the frame tangent at its starting point (the raster's centre).
    """
    lat = np.asarray(lat_deg, np.float64)
    lon = np.asarray(lon_deg, np.float64)
    east, north = to_local_km(lat[..., :-1], lon[..., :-1], lat[..., 1:], lon[..., 1:])
    return _pair(east, north)


def to_frame(vec_en: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """(east, north) vectors ``[B, ..., 2]`` into (right, forward) for headings ``[B, 2]``."""
    v = np.asarray(vec_en, np.float64)
    h = np.asarray(heading, np.float64).reshape((-1,) + (1,) * (v.ndim - 2) + (2,))
    he, hn = h[..., 0], h[..., 1]
    e, n = v[..., 0], v[..., 1]
    return _pair(e * hn - n * he, e * he + n * hn)


def from_frame(vec_rf: npt.ArrayLike, heading: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`to_frame`: (right, forward) back to (east, north)."""
    v = np.asarray(vec_rf, np.float64)
    h = np.asarray(heading, np.float64).reshape((-1,) + (1,) * (v.ndim - 2) + (2,))
    he, hn = h[..., 0], h[..., 1]
    x, y = v[..., 0], v[..., 1]
    return _pair(x * hn + y * he, -x * he + y * hn)


def motion_heading(disp_en: FloatArray, config: FeatureConfig) -> FloatArray:
    """``[B, 2]`` unit forward vectors: the direction of the latest motion, north when stopped."""
    batch = disp_en.shape[0]
    heading = np.zeros((batch, 2))
    heading[:, 1] = 1.0
    if config.frame == "north":
        return heading
    recent = disp_en[:, -config.heading_steps :, :].sum(axis=1)
    norm = _norm(recent, keepdims=True)
    moving = norm[:, 0] >= config.min_heading_km
    heading[moving] = recent[moving] / norm[moving]
    return heading


def raster_cells(
    disp_rf: npt.ArrayLike, config: FeatureConfig
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """The non-zero cells of :func:`rasterise`'s maps: flat indices into ``[B, S, N, N]`` and
    their values (no index twice)."""
    d = np.asarray(disp_rf, np.float64)
    batch, steps, _ = d.shape
    n = config.grid_n
    # Map (b, s) starts at (b * S + s) * N * N in the flat array.
    origin = np.arange(0, batch * steps * n * n, n * n, dtype=np.int64).reshape(batch, steps)
    # Continuous cell coordinates: cell i covers [i, i + 1) * cell_km - span_km.
    pos = (d + config.span_km) / config.cell_km
    if config.encoding == "onehot":
        idx = np.minimum(np.maximum(np.floor(pos), 0), n - 1).astype(np.int64)
        at = (origin + idx[..., 1] * n + idx[..., 0]).ravel()
        return at, np.ones(at.size, np.float32)
    # Bilinear: centres sit at i + 0.5; clip onto the outermost centres, never drop. The four
    # cells of one map are distinct (i0 <= N - 2).
    centre = np.minimum(np.maximum(pos - 0.5, 0.0), n - 1.0)
    i0 = np.minimum(np.floor(centre), n - 2).astype(np.int64)
    frac = (centre - i0).astype(np.float32)
    fx, fy = frac[..., 0], frac[..., 1]
    gx, gy = 1 - fx, 1 - fy
    at = origin + i0[..., 1] * n + i0[..., 0]
    cells = np.concatenate([at, at + 1, at + n, at + (n + 1)], axis=None)
    values = np.concatenate([gx * gy, fx * gy, gx * fy, fx * fy], axis=None)
    return cells, values


def rasterise(disp_rf: npt.ArrayLike, config: FeatureConfig) -> npt.NDArray[np.float32]:
    """``[B, S, N, N]`` maps of ``[B, S, 2]`` (right, forward) displacements in km."""
    batch, steps = np.shape(disp_rf)[:2]
    n = config.grid_n
    maps = np.zeros((batch, steps, n, n), dtype=np.float32)
    cells, values = raster_cells(disp_rf, config)
    maps.reshape(-1)[cells] = values
    return maps


class RasterBuffer:
    """One ``[B, S, N, N]`` raster array refilled step after step (the rollout's): each fill
    clears only the cells the previous one wrote, instead of allocating and zeroing megabytes
    (a 1,000-vessel batch's rasters are 10 MB). The maps it returns are valid until the next
    fill."""

    def __init__(self) -> None:
        self._maps: npt.NDArray[np.float32] | None = None
        self._written: npt.NDArray[np.int64] | None = None

    def fill(self, disp_rf: npt.ArrayLike, config: FeatureConfig) -> npt.NDArray[np.float32]:
        """:func:`rasterise` of ``disp_rf``, written into the buffer."""
        batch, steps = np.shape(disp_rf)[:2]
        shape = (batch, steps, config.grid_n, config.grid_n)
        if self._maps is None or self._maps.shape != shape:
            self._maps = np.zeros(shape, dtype=np.float32)
        elif self._written is not None:
            self._maps.reshape(-1)[self._written] = 0.0
        cells, values = raster_cells(disp_rf, config)
        self._maps.reshape(-1)[cells] = values
        self._written = cells
        return self._maps


def build_features(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, config: FeatureConfig
) -> FeatureBatch:
    """States for windows of ``history_steps + 1`` hourly positions ``[B, S + 1]``, oldest first."""
    lat = np.atleast_2d(np.asarray(lat_deg, np.float64))
    lon = np.atleast_2d(np.asarray(lon_deg, np.float64))
    expected = config.history_steps + 1
    assert lat.shape == lon.shape and lat.shape[-1] == expected, (
        f"windows must hold {expected} hourly positions, got lat {lat.shape}, lon {lon.shape}"
    )
    disp_en = displacements_km(lat, lon)
    return features_from_displacements(disp_en, config)


def features_from_displacements(
    disp_en: npt.ArrayLike, config: FeatureConfig, buffer: RasterBuffer | None = None
) -> FeatureBatch:
    """States from ``[B, S, 2]`` (east, north) hourly displacements in km (see build_features);
    ``buffer``: the maps are written into it (valid until its next fill)."""
    d = np.asarray(disp_en, np.float64)
    heading = motion_heading(d, config)
    disp_rf = to_frame(d, heading)
    maps = rasterise(disp_rf, config) if buffer is None else buffer.fill(disp_rf, config)
    if config.prior == "constant_velocity":
        prior = disp_rf[:, -1, :].copy()
    else:
        prior = np.zeros((d.shape[0], 2))
    return FeatureBatch(maps=maps, heading=heading, prior_km=prior)


def clip_norm_km(vec: npt.ArrayLike, max_km: float) -> FloatArray:
    """Vectors ``[..., 2]`` scaled down (never dropped) to at most ``max_km`` long."""
    v = np.asarray(vec, np.float64)
    norm = _norm(v, keepdims=True)
    scale = np.minimum(1.0, max_km / np.maximum(norm, 1e-12))
    return np.asarray(v * scale, np.float64)


def decode_action(
    batch: FeatureBatch, action_km: npt.ArrayLike, config: FeatureConfig
) -> FloatArray:
    """``[B, 2]`` (east, north) km of the next hourly move for actions in the windows' frames."""
    move_rf = clip_norm_km(batch.prior_km + np.asarray(action_km, np.float64), config.max_step_km)
    return from_frame(move_rf, batch.heading)


def encode_target(batch: FeatureBatch, move_en_km: npt.ArrayLike) -> FloatArray:
    """The action that :func:`decode_action` turns into the (east, north) km move ``move_en_km``.

    Exact for moves within ``max_step_km``; training targets are built with it.
    """
    return to_frame(np.asarray(move_en_km, np.float64), batch.heading) - batch.prior_km
