"""A regional traffic map: where ships go and how fast, per cell of about 1 km, as model input.

The displacement rasters of :mod:`service.core.features` sit in the vessel's own frame: they carry
motion, not place. A model retrained on one region learns that region's lanes, ports and
separation schemes only from an input that carries place. :class:`TrafficMap` is that input: built
from the training data's positions (and velocities where known), it holds per cell

* the traffic density (vessel-minutes per km^2, on a log scale normalised to [0, 1]),
* the mean velocity (east, north km/h), and
* the direction-free lane orientation: the mean of ``speed * (cos 2a, sin 2a)`` of the traffic's
  velocity angle ``a``, so a two-way lane shows its axis even where its mean velocity cancels.

:meth:`TrafficMap.patch` samples the N x N patch around each vessel of a batch, rotated into the
vessel's own frame (forward = the direction of its latest motion, as the rasters are), as extra
channels ``[B, C_MAP, N, N]``; the layout is :func:`service.core.features.rasterise`'s (row index
grows forward, column index right). Where the map holds no traffic, or outside its box, every
channel is exactly 0, so a model that sees zeros there behaves as the region-invariant one.

Cells: lat/lon cells of ``cell_km`` x ``cell_km`` at the map's centre latitude (east-west they
narrow with cos(lat) away from it; the patch is sampled in each vessel's own tangent frame, so its
geometry is exact and only the cell size drifts). A pyramid of coarser levels (2, 4, 8 km...) is
built beside the 1 km cells, and a patch samples the level whose cell best matches the patch's
cells (bilinear between cell centres), so a coarse patch averages instead of aliasing. On disk the
map is a compressed ``.npz`` of the occupied cells only (float16), with a content hash; in memory
each level is a table of 8 x 8-cell tiles, so a lookup is O(1) per sample.

numpy only: the service and training both import it.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from service.core.ais import MAX_STEP_KM
from service.core.geodesy import KM_PER_DEG, FloatArray, delta_lon_deg

#: The channels of a patch, in order.
CHANNELS: Final = ("density", "v_right", "v_forward", "lane_cos2", "lane_sin2")
#: Channels per patch.
C_MAP: Final = len(CHANNELS)
#: Velocity channels are km/h divided by this (30 kn = 1.0).
VELOCITY_SCALE_KMH: Final = MAX_STEP_KM
#: File format tag written into every map file.
FORMAT: Final = "vts-traffic-map/1"
#: Side of one in-memory lookup tile, in cells.
TILE: Final = 8
#: Side of a stored tile with its apron (the right and upper neighbours' edge cells).
APRON: Final = TILE + 1
#: Vessels sampled per inner chunk of :meth:`TrafficMap.patch` (keeps temporaries in cache).
CHUNK: Final = 128
#: Stored per cell (level files): density, mean v east, mean v north, axial east, axial north.
_STORED: Final = ("density", "ve_kmh", "vn_kmh", "axial_c_kmh", "axial_s_kmh")


class TrafficMapError(ValueError):
    """A traffic-map file is unreadable, of another format, or fails its content hash."""


@dataclass(frozen=True)
class TrafficMapConfig:
    """How positions become a traffic map."""

    cell_km: float = 1.0
    """Side of a level-0 cell in km (at the map's centre latitude)."""
    levels: int = 4
    """Pyramid levels: cells of cell_km * 2**k for k < levels."""
    max_cells: int = 150_000
    """Cap on level-0 cells; beyond it the least visited cells are dropped (file size)."""

    def __post_init__(self) -> None:
        assert self.cell_km > 0, f"cell_km must be positive, got {self.cell_km}"
        assert 1 <= self.levels <= 12, f"levels must be in 1..12, got {self.levels}"
        assert self.max_cells >= 1, f"max_cells must be at least 1, got {self.max_cells}"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form."""
        return asdict(self)


@dataclass(frozen=True)
class _Grid:
    """The level-0 lat/lon grid: cell (ix, iy) spans [x, x + 1) x [y, y + 1) in these units."""

    lat0_deg: float
    """Centre latitude (sets the east-west cell size in degrees)."""
    lon0_deg: float
    """Centre longitude (longitudes are taken relative to it, wrapped)."""
    lat_min_deg: float
    """Latitude of row 0's southern edge."""
    dlon_min_deg: float
    """Longitude (relative to lon0) of column 0's western edge."""
    dlat_deg: float
    dlon_deg: float
    width: int
    height: int

    def coords(self, lat_deg: FloatArray, lon_deg: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Continuous level-0 (x, y) cell coordinates of positions."""
        x = (delta_lon_deg(self.lon0_deg, lon_deg) - self.dlon_min_deg) / self.dlon_deg
        y = (np.asarray(lat_deg, np.float64) - self.lat_min_deg) / self.dlat_deg
        return x, y


@dataclass(frozen=True)
class _Level:
    """One pyramid level: occupied cells (sorted keys) and their stored values."""

    scale: int
    """Cells of this level are scale x scale level-0 cells."""
    width: int
    height: int
    keys: npt.NDArray[np.int64]
    """Sorted ``iy * width + ix`` of the occupied cells."""
    values: npt.NDArray[np.float32]
    """``[K, 5]`` per occupied cell, columns as in ``_STORED``."""


class _TileTable:
    """O(1) bilinear lookup of a level's cells: tile index -> slot, slot 0 an all-zero tile.

    Each tile of ``TILE`` x ``TILE`` cells is stored with an apron of its right and upper
    neighbours' cells (``APRON`` = ``TILE + 1`` per side), so the four corners of a bilinear sample
    share one slot: rows ``r``, ``r + 1``, ``r + APRON``, ``r + APRON + 1``. Tiles that hold no
    traffic but whose apron does get a slot too. The table holds :attr:`pad` empty columns and
    rows below the level's box (level cell ``(ix, iy)`` is table cell ``(ix + pad, iy + pad)``)
    and indices are clipped to ``[-pad, width - 1]``, so a sample anywhere below or left of the
    box reads the empty rows wherever its true corners are outside, and the box's own cell 0
    where a corner is inside. Above and right the grid itself keeps an empty margin of at least
    one cell at every level (:meth:`TrafficMap._make_grid`), so an index clipped onto the last
    cell reads zeros. No mask is needed for positions outside the map. Below and left that
    margin can vanish at the top level (the box's edge is exactly one top cell below the lowest
    point, which floating point may put in cell 0), hence the table's own empty rows: with one,
    or none (``pad`` 0, the lookup before 2026-12-17), a sample below the box read its
    upper corner one row off.
    """

    pad: int = 2
    """Empty table columns and rows below and left of the level's box."""

    def __init__(self, level: _Level) -> None:
        pad = self.pad
        self.width = level.width + pad
        self.height = level.height + pad
        self.tiles_x = -(-self.width // TILE)
        self.tiles_y = -(-self.height // TILE)
        ix = level.keys % level.width + pad
        iy = level.keys // level.width + pad
        # Every cell lands in its own tile and in the aprons of the tiles left, below and
        # below-left of it when it sits on their shared edge.
        tx, ty, lx, ly = ix // TILE, iy // TILE, ix % TILE, iy % TILE
        copies_tx, copies_ty, copies_lx, copies_ly, copies_cell = [tx], [ty], [lx], [ly], []
        copies_cell.append(np.arange(ix.size))
        for dx, dy in ((1, 0), (0, 1), (1, 1)):
            edge = ((lx == 0) | (dx == 0)) & ((ly == 0) | (dy == 0)) & (tx >= dx) & (ty >= dy)
            copies_tx.append(tx[edge] - dx)
            copies_ty.append(ty[edge] - dy)
            copies_lx.append(np.where(dx == 1, TILE, lx)[edge])
            copies_ly.append(np.where(dy == 1, TILE, ly)[edge])
            copies_cell.append(np.flatnonzero(edge))
        ctx, cty = np.concatenate(copies_tx), np.concatenate(copies_ty)
        clx, cly = np.concatenate(copies_lx), np.concatenate(copies_ly)
        cell = np.concatenate(copies_cell)
        tile = cty * self.tiles_x + ctx
        occupied, slot_of_copy = np.unique(tile, return_inverse=True)
        self.slot = np.zeros(self.tiles_x * self.tiles_y, np.int32)
        self.slot[occupied] = np.arange(1, occupied.size + 1, dtype=np.int32)
        values = np.zeros((occupied.size + 1, APRON * APRON, C_MAP), np.float32)
        values[slot_of_copy + 1, cly * APRON + clx] = level.values[cell]
        self.values = values.reshape(-1, C_MAP)
        """``[(slots + 1) * APRON**2, 5]``: row ``slot * APRON**2 + ly * APRON + lx``."""

    def row_index(self, ix: npt.NDArray[np.int32], iy: npt.NDArray[np.int32]) -> npt.NDArray[Any]:
        """Rows of :attr:`values` of integer cells (any shape); neighbours at +1 and +APRON."""
        # np.minimum/np.maximum, not np.clip: np.clip costs ~20 us of Python per call.
        pad = self.pad
        ixc = np.minimum(np.maximum(ix, -pad), self.width - 1 - pad) + pad
        iyc = np.minimum(np.maximum(iy, -pad), self.height - 1 - pad) + pad
        slot = self.slot[(iyc // TILE) * self.tiles_x + ixc // TILE]
        rows: npt.NDArray[Any] = slot * (APRON * APRON) + (iyc % TILE) * APRON + ixc % TILE
        return rows

    def gather(self, ix: npt.NDArray[Any], iy: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """``[..., 5]`` stored values at integer cells; zeros outside the level's box."""
        out: npt.NDArray[np.float32] = np.take(self.values, self.row_index(ix, iy), axis=0)
        return out


def _to_int32(x: FloatArray) -> npt.NDArray[np.int32]:
    """Whole-number floats to int32, far-off values (outside any map) held at +-2**30."""
    out: npt.NDArray[np.int32] = np.minimum(np.maximum(x, -(2.0**30)), 2.0**30).astype(np.int32)
    return out


def _aggregate(
    keys: npt.NDArray[np.int64],
    speed_ok: npt.NDArray[np.bool_],
    ve: FloatArray,
    vn: FloatArray,
    area_km2: float,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """Per occupied cell: normalised density and mean velocity and axial vectors (km/h)."""
    cells, inverse = np.unique(keys, return_inverse=True)
    count = np.bincount(inverse, minlength=cells.size).astype(np.float64)
    n_vel = np.bincount(inverse, weights=speed_ok.astype(np.float64), minlength=cells.size)
    e = np.where(speed_ok, ve, 0.0)
    n = np.where(speed_ok, vn, 0.0)
    speed = np.hypot(e, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        axial_c = np.where(speed > 0, (e * e - n * n) / speed, 0.0)
        axial_s = np.where(speed > 0, 2.0 * e * n / speed, 0.0)
    sums = [np.bincount(inverse, weights=w, minlength=cells.size) for w in (e, n, axial_c, axial_s)]
    safe = np.maximum(n_vel, 1.0)
    log_density = np.log1p(count / area_km2)
    density = log_density / max(float(log_density.max()), 1e-12)
    values = np.stack([density] + [s / safe for s in sums], axis=1).astype(np.float32)
    return cells.astype(np.int64), values


class TrafficMap:
    """Per-cell traffic density and mean velocity of a region, sampled as patches for a model.

    Build with :meth:`build`, store with :meth:`save` / :meth:`load`, sample with :meth:`patch`.
    """

    def __init__(self, config: TrafficMapConfig, grid: _Grid, levels: list[_Level]) -> None:
        self.config = config
        self._grid = grid
        self._levels = levels
        self._tables = [_TileTable(level) for level in levels]
        self.content_sha256 = self._content_hash()

    # ----------------------------------------------------------------- building
    @classmethod
    def build(
        cls,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        vel_east_kmh: npt.ArrayLike,
        vel_north_kmh: npt.ArrayLike,
        *,
        config: TrafficMapConfig | None = None,
    ) -> TrafficMap:
        """The map of positions ``[P]`` (e.g. per-minute voyage points: density = vessel-minutes).

        A NaN velocity is unknown: the point counts in the density, not in the velocity means.
        Points with a non-finite position are ignored. At least one point must be valid.
        """
        config = config or TrafficMapConfig()
        lat = np.asarray(lat_deg, np.float64).ravel()
        lon = np.asarray(lon_deg, np.float64).ravel()
        ve = np.asarray(vel_east_kmh, np.float64).ravel()
        vn = np.asarray(vel_north_kmh, np.float64).ravel()
        assert lat.shape == lon.shape == ve.shape == vn.shape, (
            f"lat, lon and velocities must have one value per point, got {lat.shape}, "
            f"{lon.shape}, {ve.shape}, {vn.shape}"
        )
        ok = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 89.0)
        if not ok.any():
            raise ValueError("a traffic map needs at least one point with a finite position")
        lat, lon, ve, vn = lat[ok], lon[ok], ve[ok], vn[ok]
        speed_ok = np.isfinite(ve) & np.isfinite(vn)
        grid = cls._make_grid(lat, lon, config)
        x, y = grid.coords(lat, lon)
        ix = np.clip(np.floor(x), 0, grid.width - 1).astype(np.int64)
        iy = np.clip(np.floor(y), 0, grid.height - 1).astype(np.int64)

        # Cap the level-0 cells: drop the points of the least visited ones.
        key0 = iy * grid.width + ix
        cells, inverse, counts = np.unique(key0, return_inverse=True, return_counts=True)
        if cells.size > config.max_cells:
            order = np.lexsort((cells, -counts))  # most visited first, ties by key
            keep_cell = np.zeros(cells.size, bool)
            keep_cell[order[: config.max_cells]] = True
            keep = keep_cell[inverse]
            ix, iy, ve, vn, speed_ok = ix[keep], iy[keep], ve[keep], vn[keep], speed_ok[keep]

        levels: list[_Level] = []
        for k in range(config.levels):
            scale = 1 << k
            width = -(-grid.width // scale)
            height = -(-grid.height // scale)
            keys = (iy // scale) * width + ix // scale
            area = (config.cell_km * scale) ** 2
            cell_keys, values = _aggregate(keys, speed_ok, ve, vn, area)
            # float16 on disk: round here so a built map and its loaded copy are identical.
            values = values.astype(np.float16).astype(np.float32)
            levels.append(_Level(scale, width, height, cell_keys, values))
        return cls(config, grid, levels)

    @staticmethod
    def _make_grid(lat: FloatArray, lon: FloatArray, config: TrafficMapConfig) -> _Grid:
        lat_lo, lat_hi = float(lat.min()), float(lat.max())
        lat0 = 0.5 * (lat_lo + lat_hi)
        # Longitudes relative to a reference point of the data, so a box across the
        # antimeridian stays one box.
        ref = float(lon[0])
        rel = delta_lon_deg(ref, lon)
        lon0 = float(ref + 0.5 * (rel.min() + rel.max()))
        rel0 = delta_lon_deg(lon0, lon)
        dlat = config.cell_km / KM_PER_DEG
        dlon = config.cell_km / (KM_PER_DEG * max(math.cos(math.radians(lat0)), 1e-3))
        # Align the box to whole top-level cells, with one cell of margin on each side.
        top = 1 << (config.levels - 1)
        lat_min = lat_lo - dlat * top
        dlon_min = float(rel0.min()) - dlon * top
        width = math.floor((float(rel0.max()) - dlon_min) / dlon) + 1 + top
        height = math.floor((lat_hi - lat_min) / dlat) + 1 + top
        width = -(-width // top) * top
        height = -(-height // top) * top
        return _Grid(
            lat0_deg=lat0,
            lon0_deg=float(delta_lon_deg(0.0, lon0)),
            lat_min_deg=lat_min,
            dlon_min_deg=dlon_min,
            dlat_deg=dlat,
            dlon_deg=dlon,
            width=width,
            height=height,
        )

    # ----------------------------------------------------------------- queries
    @property
    def n_cells(self) -> int:
        """Occupied level-0 cells."""
        return int(self._levels[0].keys.size)

    @property
    def bounds_deg(self) -> tuple[float, float, float, float]:
        """(lat_min, lon_min, lat_max, lon_max) of the map's box (lon past 180 when it wraps)."""
        g = self._grid
        lon_min = g.lon0_deg + g.dlon_min_deg
        return (
            g.lat_min_deg,
            lon_min,
            g.lat_min_deg + g.height * g.dlat_deg,
            lon_min + g.width * g.dlon_deg,
        )

    def covers(self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """True where the position's own level-0 cell holds traffic."""
        lat = np.asarray(lat_deg, np.float64)
        lon = np.asarray(lon_deg, np.float64)
        x, y = self._grid.coords(lat, lon)
        finite = np.isfinite(x) & np.isfinite(y)
        ix = np.floor(np.where(finite, x, -1.0)).astype(np.int64)
        iy = np.floor(np.where(finite, y, -1.0)).astype(np.int64)
        density = self._tables[0].gather(ix, iy)[..., 0]
        return np.asarray(finite & (density > 0))

    def sample(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, *, level: int = 0
    ) -> npt.NDArray[np.float32]:
        """``[..., 5]`` stored values at points, bilinear between cell centres, east/north frame.

        Columns: density in [0, 1], mean velocity east and north (km/h), and the lane axis
        ``mean(speed * (cos 2a, sin 2a))`` (km/h, ``a`` the traffic's angle from east). Zero where
        the map holds no traffic.
        """
        lat = np.asarray(lat_deg, np.float64)
        lon = np.asarray(lon_deg, np.float64)
        lvl = self._levels[level]
        table = self._tables[level]
        x0, y0 = self._grid.coords(lat, lon)
        finite = np.isfinite(x0) & np.isfinite(y0)
        u = np.where(finite, x0 / lvl.scale - 0.5, -1e6)
        v = np.where(finite, y0 / lvl.scale - 0.5, -1e6)
        iu, iv = np.floor(u), np.floor(v)
        fu = (u - iu).astype(np.float32)[..., None]
        fv = (v - iv).astype(np.float32)[..., None]
        r = table.row_index(_to_int32(iu), _to_int32(iv))
        vals = table.values
        out: npt.NDArray[np.float32] = (
            np.take(vals, r, axis=0) * ((1 - fu) * (1 - fv))
            + np.take(vals, r + 1, axis=0) * (fu * (1 - fv))
            + np.take(vals, r + APRON, axis=0) * ((1 - fu) * fv)
            + np.take(vals, r + APRON + 1, axis=0) * (fu * fv)
        )
        return out

    def follow_lanes(
        self,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        velocity_en_kmh: npt.ArrayLike,
        *,
        steps: int = 4,
        substeps: int = 6,
        min_axis_kmh: float = 1.0,
        level: int = 1,
    ) -> FloatArray:
        """``[B, steps, 2]`` (east, north) km from the origin after 1..steps h along the lanes.

        A kinematic prior that uses the map: each vessel keeps its own speed, but at every
        substep (1 h / ``substeps``) turns onto the local lane axis (the direction of the two along
        the axis closer to its current course) where the map's lane axis is at least
        ``min_axis_kmh`` strong; elsewhere (no traffic, crossing flows) it keeps its course, as
        constant velocity does. A vessel with zero velocity stays put.
        """
        lat = np.asarray(lat_deg, np.float64).ravel()
        lon = np.asarray(lon_deg, np.float64).ravel()
        vel = np.asarray(velocity_en_kmh, np.float64).reshape(-1, 2).copy()
        speed = np.hypot(vel[:, 0], vel[:, 1])
        lvl = self._levels[level]
        table = self._tables[level]
        g = self._grid
        # Positions as level cell coordinates (cell centres at integers) of the origin plus the
        # east/north km travelled, in the frame tangent at the origin (as from_local_km).
        x0, y0 = g.coords(lat, lon)
        finite = np.isfinite(x0) & np.isfinite(y0)
        x0 = np.where(finite, x0 / lvl.scale - 0.5, -1e6)
        y0 = np.where(finite, y0 / lvl.scale - 0.5, -1e6)
        cos_lat = np.maximum(np.cos(np.radians(np.where(finite, lat, 0.0))), 1e-6)
        gx = 1.0 / (KM_PER_DEG * cos_lat * g.dlon_deg * lvl.scale)
        gy = 1.0 / (KM_PER_DEG * g.dlat_deg * lvl.scale)
        vals = table.values[:, 3:5]
        dt_h = 1.0 / substeps
        pos = np.zeros((lat.size, 2))
        out = np.zeros((lat.size, steps, 2))
        moving = speed > 0
        for step in range(steps):
            for _ in range(substeps):
                u = x0 + gx * pos[:, 0]
                v = y0 + gy * pos[:, 1]
                iu, iv = np.floor(u), np.floor(v)
                fu, fv = (u - iu)[:, None], (v - iv)[:, None]
                r = table.row_index(_to_int32(iu), _to_int32(iv))
                axial = (
                    vals[r] * ((1 - fu) * (1 - fv))
                    + vals[r + 1] * (fu * (1 - fv))
                    + vals[r + APRON] * ((1 - fu) * fv)
                    + vals[r + APRON + 1] * (fu * fv)
                )
                strength = np.hypot(axial[:, 0], axial[:, 1])
                strong = (strength >= min_axis_kmh) & moving
                angle = 0.5 * np.arctan2(axial[:, 1], axial[:, 0])
                axis_e, axis_n = np.cos(angle), np.sin(angle)
                flip = np.where(axis_e * vel[:, 0] + axis_n * vel[:, 1] < 0, -speed, speed)
                vel[:, 0] = np.where(strong, flip * axis_e, vel[:, 0])
                vel[:, 1] = np.where(strong, flip * axis_n, vel[:, 1])
                pos += vel * dt_h
            out[:, step] = pos
        return out

    def level_for(self, cell_km: float) -> int:
        """The pyramid level a patch of ``cell_km`` cells samples: the coarsest not above it."""
        ratio = cell_km / self.config.cell_km
        k = math.floor(math.log2(ratio) + 1e-9) if ratio >= 1.0 else 0
        return min(max(k, 0), len(self._levels) - 1)

    def patch(
        self,
        lat_deg: npt.ArrayLike,
        lon_deg: npt.ArrayLike,
        heading: npt.ArrayLike,
        *,
        grid_n: int = 16,
        span_km: float = MAX_STEP_KM,
        level: int | None = None,
    ) -> npt.NDArray[np.float32]:
        """``[B, C_MAP, N, N]`` patches around vessels ``[B]`` in their own frames.

        ``heading`` is ``[B, 2]`` unit (east, north) of each vessel's forward axis
        (:attr:`service.core.features.FeatureBatch.heading`). Cell ``(iy, ix)`` of a patch is
        centred ``((ix + 0.5) * c - span_km, (iy + 0.5) * c - span_km)`` km (right, forward) from
        the vessel, ``c = 2 span_km / grid_n``. Channels as :data:`CHANNELS`: density in [0, 1],
        mean velocity (right, forward) and lane orientation (cos 2phi, sin 2phi; phi from forward
        towards right) in units of :data:`VELOCITY_SCALE_KMH`. ``level`` overrides the pyramid
        level (default :meth:`level_for` the patch cell). Zero wherever the map has no traffic.
        """
        lat = np.asarray(lat_deg, np.float64).ravel()
        lon = np.asarray(lon_deg, np.float64).ravel()
        h = np.asarray(heading, np.float64).reshape(-1, 2)
        batch = lat.size
        assert lon.size == batch and h.shape[0] == batch, (
            f"lat, lon and heading must hold one row per vessel, got {lat.shape}, {lon.shape}, "
            f"{h.shape}"
        )
        assert grid_n >= 1 and span_km > 0, f"bad patch size grid_n={grid_n}, span_km={span_km}"
        cell = 2.0 * span_km / grid_n
        k = self.level_for(cell) if level is None else level
        out = np.empty((batch, C_MAP, grid_n, grid_n), np.float32)
        centres = ((np.arange(grid_n) + 0.5) * cell - span_km).astype(np.float32)
        for start in range(0, batch, CHUNK):
            rows = slice(start, start + CHUNK)
            self._sample(out[rows], lat[rows], lon[rows], h[rows], centres, k)
        return out

    def _sample(
        self,
        out: npt.NDArray[np.float32],
        lat: FloatArray,
        lon: FloatArray,
        h: FloatArray,
        centres: npt.NDArray[np.float32],
        k: int,
    ) -> None:
        """Fill ``out`` ``[b, 5, N, N]`` with the patches of one chunk of vessels."""
        lvl = self._levels[k]
        table = self._tables[k]
        g = self._grid
        f32 = np.float32
        # Patch cell centres in the vessel frame -> east/north km -> level-k cell units, with the
        # bilinear weights between level-k cell centres (centre of cell i at i + 0.5).
        x0, y0 = g.coords(lat, lon)
        finite = np.isfinite(x0) & np.isfinite(y0) & np.isfinite(h).all(axis=1)
        x0 = np.where(finite, x0 / lvl.scale - 0.5, -1e6)
        y0 = np.where(finite, y0 / lvl.scale - 0.5, -1e6)
        cos_lat = np.maximum(np.cos(np.radians(np.where(finite, lat, 0.0))), 1e-6)
        gx = 1.0 / (KM_PER_DEG * cos_lat * g.dlon_deg * lvl.scale)
        gy = 1.0 / (KM_PER_DEG * g.dlat_deg * lvl.scale)
        he = np.where(finite, h[:, 0], 0.0)
        hn = np.where(finite, h[:, 1], 1.0)
        base_x, base_y = np.floor(x0), np.floor(y0)
        # u = x0 + gx * east, east = right * hn + fwd * he (from_frame); v likewise with north.
        col = centres[None, None, :]
        row = centres[None, :, None]
        u = (gx * hn).astype(f32)[:, None, None] * col + (gx * he).astype(f32)[:, None, None] * row
        u += (x0 - base_x).astype(f32)[:, None, None]
        v = (gy * hn).astype(f32)[:, None, None] * row - (gy * he).astype(f32)[:, None, None] * col
        v += (y0 - base_y).astype(f32)[:, None, None]
        iu = np.floor(u)
        iv = np.floor(v)
        fu = u - iu
        fv = v - iv
        ix = iu.astype(np.int32) + _to_int32(base_x)[:, None, None]
        iy = iv.astype(np.int32) + _to_int32(base_y)[:, None, None]
        r = table.row_index(ix, iy)  # [b, N, N]
        vals = table.values
        gu = 1 - fu
        gv = 1 - fv
        # [b, N, N, 5]: density, ve, vn, axial c, axial s (east/north frame)
        s = np.take(vals, r, axis=0) * (gu * gv)[..., None]
        s += np.take(vals, r + 1, axis=0) * (fu * gv)[..., None]
        s += np.take(vals, r + APRON, axis=0) * (gu * fv)[..., None]
        s += np.take(vals, r + APRON + 1, axis=0) * (fu * fv)[..., None]
        s = np.moveaxis(s, -1, 1)  # [b, 5, N, N] view

        he1 = he.astype(f32)[:, None, None]
        hn1 = hn.astype(f32)[:, None, None]
        c2 = he1 * he1 - hn1 * hn1  # cos 2beta, beta = forward angle from east
        s2 = 2.0 * he1 * hn1
        inv = f32(1.0 / VELOCITY_SCALE_KMH)
        out[:, 0] = s[:, 0]
        out[:, 1] = (s[:, 1] * hn1 - s[:, 2] * he1) * inv
        out[:, 2] = (s[:, 1] * he1 + s[:, 2] * hn1) * inv
        out[:, 3] = (s[:, 3] * c2 + s[:, 4] * s2) * inv
        out[:, 4] = (s[:, 3] * s2 - s[:, 4] * c2) * inv

    # ----------------------------------------------------------------- storage
    def _arrays(self) -> dict[str, npt.NDArray[Any]]:
        arrays: dict[str, npt.NDArray[Any]] = {}
        for k, lvl in enumerate(self._levels):
            big = lvl.width * lvl.height >= 2**31
            arrays[f"keys_{k}"] = lvl.keys.astype(np.int64 if big else np.uint32)
            arrays[f"values_{k}"] = lvl.values.astype(np.float16)
        return arrays

    def _meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": self.config.to_dict(),
            "grid": asdict(self._grid),
            "levels": [
                {"scale": lvl.scale, "width": lvl.width, "height": lvl.height}
                for lvl in self._levels
            ],
            "stored": list(_STORED),
            "channels": list(CHANNELS),
        }

    def _content_hash(self) -> str:
        digest = hashlib.sha256(json.dumps(self._meta(), sort_keys=True).encode())
        for name, arr in sorted(self._arrays().items()):
            digest.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
            digest.update(np.ascontiguousarray(arr).tobytes())
        return digest.hexdigest()

    def to_bytes(self) -> bytes:
        """The ``.npz`` file's bytes (deterministic for one map)."""
        meta = dict(self._meta(), content_sha256=self.content_sha256)
        buffer = io.BytesIO()
        arrays = dict(self._arrays(), meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
        np.savez_compressed(buffer, allow_pickle=False, **arrays)
        return buffer.getvalue()

    def save(self, path: Path) -> None:
        """Write the map as a compressed ``.npz`` (occupied cells only, float16)."""
        Path(path).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, path: Path) -> TrafficMap:
        """Read a file written by :meth:`save`; TrafficMapError unless its content hash holds."""
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                meta = json.loads(bytes(data["meta"]).decode())
                if meta.get("format") != FORMAT:
                    raise TrafficMapError(f"{path}: not a {FORMAT} file ({meta.get('format')!r})")
                arrays = {name: np.asarray(data[name]) for name in data.files if name != "meta"}
            config = TrafficMapConfig(**meta["config"])
            grid = _Grid(**meta["grid"])
            levels = [
                _Level(
                    scale=int(spec["scale"]),
                    width=int(spec["width"]),
                    height=int(spec["height"]),
                    keys=arrays[f"keys_{k}"].astype(np.int64),
                    values=arrays[f"values_{k}"].astype(np.float32),
                )
                for k, spec in enumerate(meta["levels"])
            ]
        except TrafficMapError:
            raise
        except (OSError, ValueError, KeyError, TypeError, AssertionError) as exc:
            raise TrafficMapError(f"{path}: unreadable traffic map: {exc}") from exc
        tmap = cls(config, grid, levels)
        if tmap.content_sha256 != meta.get("content_sha256"):
            raise TrafficMapError(
                f"{path}: content hash {tmap.content_sha256} differs from the recorded "
                f"{meta.get('content_sha256')}: the file is corrupt or was edited"
            )
        return tmap

    def __repr__(self) -> str:
        return (
            f"TrafficMap(cells={self.n_cells}, levels={len(self._levels)}, "
            f"cell_km={self.config.cell_km}, sha={self.content_sha256[:12]})"
        )
