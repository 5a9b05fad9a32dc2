"""Data augmentation for the displacement maps: reflections, rotations, start offsets in the hour.

Every transform acts on the hourly moves of a window, each measured in the tangent frame at its own
start (as :func:`service.core.features.displacements_km` measures them), and re-integrates the
positions
from the window's first point with :func:`service.core.geodesy.from_local_km`. The features of a
transformed window are therefore exactly the transformed features (the state is translation
invariant, so where the window starts does not matter), and the future points move with the history.

- :func:`reflect_windows` mirrors a window across its forward axis (the direction of the latest
  motion, the motion frame's forward): a vessel turning to port becomes one turning to starboard.
  It is valid in either frame.
- :func:`rotate_windows` turns a whole window about its origin; it only changes the state in the
  north-up frame (in the motion frame the features are rotation invariant by construction).
- start offsets within the hour (new windows of the same voyages) are
  :func:`training.data.dataset.windows_at_offsets`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from service.core.ais import HISTORY_STEPS
from service.core.features import FeatureConfig, displacements_km
from service.core.geodesy import FloatArray, from_local_km

if TYPE_CHECKING:
    import polars as pl

    from training.data.dataset import Windows


def integrate_moves(
    lat0_deg: FloatArray, lon0_deg: FloatArray, moves_en_km: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Positions ``[B, S + 1]`` from start points ``[B]`` and (east, north) km moves ``[B, S, 2]``.

    Each move is applied in the frame tangent at its start; NaN moves give NaN positions onwards.
    """
    batch, steps, _ = moves_en_km.shape
    lat = np.empty((batch, steps + 1))
    lon = np.empty((batch, steps + 1))
    lat[:, 0], lon[:, 0] = lat0_deg, lon0_deg
    for k in range(steps):
        lat[:, k + 1], lon[:, k + 1] = from_local_km(
            lat[:, k], lon[:, k], moves_en_km[:, k, 0], moves_en_km[:, k, 1]
        )
    return lat, lon


def _transform_moves(
    windows: Windows, matrices: npt.NDArray[np.float64], index: npt.NDArray[np.bool_]
) -> Windows:
    """Apply per-window 2 x 2 linear maps ``[S, 2, 2]`` to the moves of the selected windows."""
    lat = windows.lat.copy()
    lon = windows.lon.copy()
    if index.any():
        moves = displacements_km(windows.lat[index], windows.lon[index])  # [B, 14, 2]
        moved = np.einsum("bij,bsj->bsi", matrices[index], moves)
        new_lat, new_lon = integrate_moves(windows.lat[index, 0], windows.lon[index, 0], moved)
        lat[index], lon[index] = new_lat, new_lon
    # cog is not transformed consistently by every map; it is only for dead reckoning baselines.
    cog = windows.cog_deg.copy()
    cog[index] = np.nan
    return dataclasses.replace(windows, lat=lat, lon=lon, cog_deg=cog)


def forward_axis(windows: Windows, config: FeatureConfig) -> FloatArray:
    """``[S, 2]`` unit (east, north) direction of each window's latest motion (north if stopped)."""
    h = HISTORY_STEPS + 1
    hist = displacements_km(windows.lat[:, :h], windows.lon[:, :h])
    recent = hist[:, -config.heading_steps :, :].sum(axis=1)
    norm = np.linalg.norm(recent, axis=-1, keepdims=True)
    axis = np.tile(np.array([0.0, 1.0]), (len(windows), 1))
    moving = norm[:, 0] >= config.min_heading_km
    axis[moving] = recent[moving] / norm[moving]
    return axis


def reflect_windows(
    windows: Windows, index: npt.NDArray[np.bool_], config: FeatureConfig
) -> Windows:
    """Windows with those selected by ``index`` mirrored across their forward axis."""
    h = forward_axis(windows, config)
    # Reflection across the unit vector h: 2 h h^T - I.
    mats = 2.0 * np.einsum("bi,bj->bij", h, h) - np.eye(2)[None]
    return _transform_moves(windows, mats, np.asarray(index, bool))


def rotate_windows(
    windows: Windows, angle_rad: npt.NDArray[np.float64], index: npt.NDArray[np.bool_]
) -> Windows:
    """Windows with those selected by ``index`` rotated counter-clockwise by ``angle_rad`` [S]."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    mats = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return _transform_moves(windows, mats, np.asarray(index, bool))


def random_augment(
    windows: Windows,
    config: FeatureConfig,
    rng: np.random.Generator,
    *,
    reflect_p: float = 0.5,
    rotate: bool | None = None,
) -> Windows:
    """A random reflection (probability ``reflect_p``) and, in the north frame, a random rotation.

    ``rotate`` defaults to ``config.frame == "north"`` (a rotation changes nothing in the motion
    frame but costs time).
    """
    out = windows
    if reflect_p > 0:
        out = reflect_windows(out, rng.random(len(out)) < reflect_p, config)
    if rotate is None:
        rotate = config.frame == "north"
    if rotate:
        angles = rng.uniform(-np.pi, np.pi, len(out))
        out = rotate_windows(out, angles, np.ones(len(out), bool))
    return out


#: Added to a voyage's index for its time-reversed copy (:func:`reversed_points`).
REVERSED_VOYAGE_OFFSET = 1 << 30


def reversed_points(points: pl.DataFrame, voyage_idx: npt.ArrayLike) -> pl.DataFrame:
    """The per-minute points of the voyages ``voyage_idx`` sailed backwards in time: the point
    at ``t`` moves to ``t_first + t_last - t`` (whole minutes stay whole minutes), each voyage
    gets index ``+ REVERSED_VOYAGE_OFFSET``, and a reported COG turns by 180 degrees. A vessel
    that slowed into an anchorage becomes one that leaves it, a turn to port stays a turn to port
    seen from the other end: the same waters, other motions, for training windows only."""
    import polars as pl

    keep = pl.col("voyage_idx").is_in(np.unique(np.asarray(voyage_idx)).tolist())
    sel = points.filter(keep)
    span = pl.col("t_s").min().over("voyage_idx") + pl.col("t_s").max().over("voyage_idx")
    out = sel.with_columns(
        (span - pl.col("t_s")).alias("t_s"),
        (pl.col("voyage_idx").cast(pl.Int64) + REVERSED_VOYAGE_OFFSET)
        .cast(points.schema["voyage_idx"])
        .alias("voyage_idx"),
        (pl.col("cog_deg") + 180.0) % 360.0,
    )
    if "voyage_id" in out.columns:
        out = out.with_columns(pl.col("voyage_id") + "/reversed")
    return out.sort(["voyage_idx", "t_s"])


#: Added to a voyage's index for its speed-warped copy (:func:`warped_points`); below
#: :data:`REVERSED_VOYAGE_OFFSET`, so a voyage, its reversed and its warped copies never collide.
WARPED_VOYAGE_OFFSET = 1 << 28


def warp_factors(
    voyage_idx: npt.ArrayLike, max_factor: float, seed: int, *, slower_only: bool = False
) -> FloatArray:
    """One speed factor per voyage of ``voyage_idx``, log-uniform in ``[1 / max_factor,
    max_factor]`` (``slower_only``: in ``[1 / max_factor, 1]``), drawn with ``seed`` (the same
    voyages and seed give the same factors)."""
    assert max_factor >= 1.0, f"max_factor must be >= 1, got {max_factor}"
    n = np.asarray(voyage_idx).size
    log_f = np.log(max_factor)
    hi = 0.0 if slower_only else log_f
    return np.asarray(np.exp(np.random.default_rng(seed).uniform(-log_f, hi, n)), np.float64)


def warped_points(
    points: pl.DataFrame, voyage_idx: npt.ArrayLike, factors: npt.ArrayLike
) -> pl.DataFrame:
    """The per-minute points of the voyages ``voyage_idx`` sailed ``factors`` (one per voyage)
    times as fast along the same path: minute ``m`` of a copy is its voyage's position at
    ``factor * m`` minutes (linear between the per-minute points), a reported SOG scales by the
    factor and COG is kept. Every turn, stop and lane stays where it was; only the timing
    changes, so the model sees the same geometry at the speeds of other waters (harbour craft,
    coasters, fast ferries). A copy is its voyage's index ``+ WARPED_VOYAGE_OFFSET``; a copy
    shorter than a window yields none. For training windows only."""
    import polars as pl

    from service.core.resample import interp_track

    ids = np.asarray(voyage_idx, np.int64).ravel()
    fac = np.broadcast_to(np.asarray(factors, np.float64), ids.shape)
    assert (fac > 0.0).all(), "speed factors must be positive"
    factor_of = dict(zip(ids.tolist(), fac.tolist(), strict=True))
    cols: list[str] = ["voyage_idx", "mmsi", "t_s", "lat", "lon"]
    extra: list[str] = [c for c in ("sog_kn", "cog_deg") if c in points.columns]
    sel = (
        points.filter(pl.col("voyage_idx").is_in(ids.tolist()))
        .select(cols + extra)
        .sort(["voyage_idx", "t_s"])
    )
    voy = sel.get_column("voyage_idx").cast(pl.Int64).to_numpy()
    t = sel.get_column("t_s").cast(pl.Int64).to_numpy()
    lat = sel.get_column("lat").to_numpy()
    lon = sel.get_column("lon").to_numpy()
    mmsi = sel.get_column("mmsi").cast(pl.Int64).to_numpy()
    sog = sel.get_column("sog_kn").to_numpy() if "sog_kn" in extra else None
    cog = sel.get_column("cog_deg").to_numpy() if "cog_deg" in extra else None
    first = np.concatenate(([True], voy[1:] != voy[:-1])) if voy.size else np.zeros(0, bool)
    starts = np.flatnonzero(first).astype(np.int64)
    stops = np.append(starts[1:], voy.size).astype(np.int64)
    parts: dict[str, list[npt.NDArray[np.generic]]] = {c: [] for c in cols + extra}
    for a, b in zip(starts, stops, strict=True):
        factor = factor_of[int(voy[a])]
        t0 = int(t[a])
        minutes = int((t[b - 1] - t0) // (60.0 * factor)) + 1
        t_new = t0 + 60 * np.arange(minutes, dtype=np.int64)
        src = t0 + factor * (t_new - t0).astype(np.float64)
        w_lat, w_lon = interp_track(t[a:b].astype(np.float64), lat[a:b], lon[a:b], src)
        near = a + np.minimum(np.searchsorted(t[a:b], src), b - a - 1)
        parts["voyage_idx"].append(np.full(minutes, voy[a] + WARPED_VOYAGE_OFFSET))
        parts["mmsi"].append(np.full(minutes, mmsi[a]))
        parts["t_s"].append(t_new)
        parts["lat"].append(w_lat)
        parts["lon"].append(w_lon)
        if sog is not None:
            parts["sog_kn"].append(sog[near] * factor)
        if cog is not None:
            parts["cog_deg"].append(cog[near])
    data = {c: (np.concatenate(v) if v else np.zeros(0)) for c, v in parts.items()}
    out = pl.DataFrame(data).with_columns(
        pl.col(c).cast(points.schema[c]) for c in ("voyage_idx", "mmsi", "t_s")
    )
    return out.sort(["voyage_idx", "t_s"])
