"""The DESIGN's "How forecasts are judged" protocol, run offline on the raw reports.

For every test voyage of a prepared dataset, its raw reports (straight from its raw file, a
bundled tracktable file or the dataset's own input read as ``vts prepare`` read it; not the
resampled points) are replayed in time order into the service's own
:class:`service.window_store.InProcessWindowStore` with the deployed window rules
(:func:`service.resources.window_policy` of the default settings: 10 h window, position jumps over
30 kn and course flips rejected, one fix kept per 300 s slot). On the hourly UTC grid, each
vessel gets a forecast when its cleaned track (:func:`training.data.cleaning.clean`: no fix implying
over 30 kn) is continuous (no gap over 1 h) over the previous 10 h and the next 4 h. Every method
forecasts from :func:`service.core.resample.hourly_history` of the stored window, anchored at the
vessel's latest report (the forecast's origin); the API's own answer
(:func:`service.forecasting.forecast_tracks`: CNN-PPO, or a named fallback when the window holds
less than 10 h) is recorded beside them. The truth is the cleaned track at origin + k h.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from service.config import Settings
from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H, MAX_SOG_KN, STEP_S, VOYAGE_GAP_S
from service.core.resample import hourly_history, interp_track
from service.core.state import FINE_POINTS, fine_track, lead_positions
from service.forecasting import ServingPolicy, forecast_tracks
from service.report_validation import Fix
from service.resources import window_policy
from service.window_store import InProcessWindowStore, Track, WindowPolicy
from training.data.cleaning import CleaningConfig, clean
from training.data.readers import read_traj
from training.evaluation.comparison import SampleSet


@dataclass
class ReplayStats:
    """Counts of what the replay saw, for the report."""

    voyages: int = 0
    """Test voyages replayed."""
    voyages_with_samples: int = 0
    """Voyages that produced at least one forecast."""
    raw_reports: int = 0
    """Raw reports replayed."""
    stored: int = 0
    """Reports the window store accepted."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Reports the store refused, by reason."""
    grid_hours: int = 0
    """Hourly grid points visited."""
    samples: int = 0
    """Forecasts made (grid hours with 10 h behind and 4 h ahead of continuous track)."""
    history_h: dict[str, int] = field(default_factory=dict)
    """Whole hours of continuous stored window behind each sample's origin, by value (the model
    needs 10)."""
    api_methods: dict[str, int] = field(default_factory=dict)
    """What the API answered with (``cnn-ppo`` or a fallback), by method."""
    kept_after_cut: int | None = None
    """A time split's forecasts at or after its cut (:meth:`Replay.after`); None: no cut."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


@dataclass
class ReplaySample:
    """One judged forecast: the hourly history, the truth, and the API's own answer."""

    hist_lat: np.ndarray
    """``[11]`` hourly history (deg) of the stored window."""
    hist_lon: np.ndarray
    true_lat: np.ndarray
    """``[4]`` cleaned track at origin + 1..4 h (deg)."""
    true_lon: np.ndarray
    origin_t_s: float
    """The vessel's latest report time (epoch s)."""
    api_method: str | None = None
    """What :func:`service.forecasting.forecast_tracks` answered with under the deployed rules."""
    api_history_h: int | None = None
    api_lat: np.ndarray | None = None
    """``[4]`` the API's forecast (deg)."""
    api_lon: np.ndarray | None = None
    lead_lat: np.ndarray | None = None
    """``[4]`` the stored window at :func:`service.core.priors.lead_times_s` of the origin."""
    lead_lon: np.ndarray | None = None
    fine_lat: np.ndarray | None = None
    """``[FINE_POINTS]`` the stored window's 5-minute fine track (what a gated model reads)."""
    fine_lon: np.ndarray | None = None
    sog_kn: float = float("nan")
    """The latest stored fix's SOG (kn), NaN where not reported."""
    cog_deg: float = float("nan")
    track: Track | None = None
    """The stored window at the origin (kept with ``keep_tracks``), what the API forecasts from."""


def track_leads(track: Track) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``[4]`` lead positions of a stored window (:func:`service.core.priors.lead_times_s` of its
    latest fix), taken from the service's own 5-minute fine track of it
    (:func:`service.core.state.fine_track`, :func:`service.core.state.lead_positions`), so the
    prior gate sees the evidence the served model sees; then that fine track's lat and lon."""
    lat, lon = fine_track(track.t_s, track.lat_deg, track.lon_deg)
    lead_lat, lead_lon = lead_positions(lat[None, :], lon[None, :])
    return lead_lat[0], lead_lon[0], lat, lon


def _continuous(t_s: np.ndarray, lo_s: float, hi_s: float) -> bool:
    """Whether sorted times ``t_s`` cover ``[lo_s, hi_s]`` with no gap over 1 h."""
    i0 = int(np.searchsorted(t_s, lo_s, side="right")) - 1
    i1 = int(np.searchsorted(t_s, hi_s, side="left"))
    if i0 < 0 or i1 >= len(t_s):
        return False
    return bool(np.all(np.diff(t_s[i0 : i1 + 1]) <= VOYAGE_GAP_S))


async def replay_track(
    mmsi: int,
    raw: pl.DataFrame,
    clean_t: np.ndarray,
    clean_lat: np.ndarray,
    clean_lon: np.ndarray,
    stats: ReplayStats,
    *,
    api_policy: ServingPolicy | None = None,
    window: WindowPolicy | None = None,
    keep_tracks: bool = False,
) -> list[ReplaySample]:
    """Replay one vessel's raw reports ``raw`` (mmsi, t_s, lat, lon, sorted by time) hour by hour
    into a fresh window store; the cleaned track ``clean_*`` gives continuity and truth.

    The store applies ``window`` (default: the deployed settings'). With ``api_policy`` each
    sample also records what :func:`service.forecasting.forecast_tracks` (the API's forecast)
    answers from the same stored window. Counts go into ``stats``.
    """
    store = InProcessWindowStore(window or window_policy(Settings()))
    t = raw.get_column("t_s").to_numpy()
    lat = raw.get_column("lat").to_numpy()
    lon = raw.get_column("lon").to_numpy()
    sog = raw.get_column("sog_kn").to_numpy() if "sog_kn" in raw.columns else None
    cog = raw.get_column("cog_deg").to_numpy() if "cog_deg" in raw.columns else None
    samples: list[ReplaySample] = []
    if len(t) == 0 or len(clean_t) == 0:
        return samples
    first_grid = int(np.ceil(t[0] / STEP_S)) * STEP_S
    cursor = 0
    last_origin = None
    for g in range(first_grid, int(t[-1]) + 1, STEP_S):
        stats.grid_hours += 1
        upto = int(np.searchsorted(t, g, side="right"))
        fixes = [
            Fix(
                mmsi=mmsi,
                t_s=int(t[i]),
                lat_deg=float(lat[i]),
                lon_deg=float(lon[i]),
                sog_kn=None if sog is None or not np.isfinite(sog[i]) else float(sog[i]),
                cog_deg=None if cog is None or not np.isfinite(cog[i]) else float(cog[i]),
            )
            for i in range(cursor, upto)
        ]
        cursor = upto
        if fixes:
            for outcome in await store.ingest(fixes, now_s=time.time()):
                if outcome.result.accepted:
                    stats.stored += 1
                else:
                    key = str(outcome.result.value)
                    stats.rejected[key] = stats.rejected.get(key, 0) + 1
        track = await store.window(mmsi)
        if track is None or len(track) < 2:
            continue
        origin = float(track.t_s[-1])
        if origin == last_origin:
            continue
        if not _continuous(
            clean_t, origin - HISTORY_STEPS * STEP_S, origin + MAX_HORIZON_H * STEP_S
        ):
            continue
        hist = hourly_history(track.t_s, track.lat_deg, track.lon_deg, steps=HISTORY_STEPS)
        key = str(hist.history_h)
        stats.history_h[key] = stats.history_h.get(key, 0) + 1
        tq = origin + STEP_S * np.arange(1, MAX_HORIZON_H + 1, dtype=np.float64)
        true_lat, true_lon = interp_track(clean_t, clean_lat, clean_lon, tq)
        sample = ReplaySample(hist.lat_deg, hist.lon_deg, true_lat, true_lon, origin)
        sample.lead_lat, sample.lead_lon, sample.fine_lat, sample.fine_lon = track_leads(track)
        sample.sog_kn, sample.cog_deg = float(track.sog_kn[-1]), float(track.cog_deg[-1])
        if keep_tracks:
            sample.track = track
        if api_policy is not None:
            (answer,) = forecast_tracks(tracks=[track], policy=api_policy)
            assert answer.origin_t_s == origin, "the API's origin is the latest stored fix"
            sample.api_method = str(answer.method)
            sample.api_history_h = answer.history_h
            sample.api_lat = np.array([p.lat_deg for p in answer.points])
            sample.api_lon = np.array([p.lon_deg for p in answer.points])
        samples.append(sample)
        last_origin = origin
    return samples


def thin_reports(raw: pl.DataFrame, interval_s: int) -> pl.DataFrame:
    """The first report of every ``interval_s`` slot since the first report (``raw`` sorted by
    time, one vessel)."""
    if raw.height == 0:
        return raw
    t0 = int(raw.get_column("t_s").min())  # type: ignore[arg-type]
    slot = (pl.col("t_s") - t0) // interval_s
    return (
        raw.with_columns(slot.alias("_slot"))
        .unique("_slot", keep="first", maintain_order=True)
        .drop("_slot")
    )


#: Half the span of :func:`track_velocity`'s central difference (s).
TRACK_VELOCITY_HALF_S = 60.0


def track_velocity(
    raw: pl.DataFrame,
    clean_t: np.ndarray,
    clean_lat: np.ndarray,
    clean_lon: np.ndarray,
    half_s: float = TRACK_VELOCITY_HALF_S,
) -> pl.DataFrame:
    """``raw`` (one vessel) with ``sog_kn`` / ``cog_deg`` of the cleaned track's central
    difference over ``t +- half_s``: an instantaneous velocity, as a GPS's Doppler SOG/COG is,
    not the lagging chord from the previous report (:func:`chord_velocity`). It reads the
    track ``half_s`` after the report, a minute against the 1-4 h forecast. NaN where that span
    leaves the cleaned track or implies more than the 30 kn the service accepts."""
    from service.core.geodesy import bearing_deg, implied_speed_kn

    t = raw.get_column("t_s").to_numpy().astype(np.float64)
    if t.size == 0 or clean_t.size < 2:
        return chord_velocity(raw)
    lat0, lon0 = interp_track(clean_t, clean_lat, clean_lon, t - half_s)
    lat1, lon1 = interp_track(clean_t, clean_lat, clean_lon, t + half_s)
    speed = implied_speed_kn(t - half_s, lat0, lon0, t + half_s, lat1, lon1)
    inside = (t - half_s >= clean_t[0]) & (t + half_s <= clean_t[-1])
    ok = inside & (speed <= MAX_SOG_KN)
    sog = np.where(ok, speed, np.nan)
    cog = np.where(ok, bearing_deg(lat0, lon0, lat1, lon1) % 360.0, np.nan)
    return raw.with_columns(pl.Series("sog_kn", sog), pl.Series("cog_deg", cog))


def chord_velocity(raw: pl.DataFrame) -> pl.DataFrame:
    """``raw`` (one vessel, sorted by time) with ``sog_kn`` / ``cog_deg`` of the chord from the
    previous report (NaN for the first one, a repeated second and a chord over the 30 kn the
    service accepts as a SOG)."""
    from service.core.geodesy import bearing_deg, implied_speed_kn

    t = raw.get_column("t_s").to_numpy().astype(np.float64)
    lat = raw.get_column("lat").to_numpy()
    lon = raw.get_column("lon").to_numpy()
    sog = np.full(t.size, np.nan)
    cog = np.full(t.size, np.nan)
    if t.size > 1:
        moved = np.diff(t) > 0
        speed = implied_speed_kn(t[:-1], lat[:-1], lon[:-1], t[1:], lat[1:], lon[1:])
        sog[1:] = np.where(moved & (speed <= MAX_SOG_KN), speed, np.nan)
        cog[1:] = np.where(moved, bearing_deg(lat[:-1], lon[:-1], lat[1:], lon[1:]) % 360.0, np.nan)
    return raw.with_columns(pl.Series("sog_kn", sog), pl.Series("cog_deg", cog))


@dataclass(frozen=True)
class Replay:
    """What :func:`replay_samples` returns."""

    samples: SampleSet
    """Name ``"replay"``; groups = voyage_idx."""
    stats: ReplayStats
    origin_t_s: np.ndarray
    """``[R]`` origin times (epoch s)."""
    api_lat: np.ndarray | None
    """``[R, 4]`` the API's answers (deg), None without an ``api_policy``."""
    api_lon: np.ndarray | None
    api_methods: list[str] | None
    """``[R]`` what produced each API answer."""
    tracks: list[Track] | None = None
    """``[R]`` the stored window at each origin (``keep_tracks``), to re-forecast with any
    serving policy through :func:`service.forecasting.forecast_tracks`."""

    def after(self, cut_s: float) -> Replay:
        """Only the forecasts whose origin is at or after ``cut_s`` (a time split's test part);
        ``stats.api_methods`` counts those, ``stats.kept_after_cut`` says how many."""
        idx = np.flatnonzero(self.origin_t_s >= cut_s)
        methods = None if self.api_methods is None else [self.api_methods[i] for i in idx]
        stats = ReplayStats(**self.stats.to_dict())
        if methods is not None:
            stats.api_methods = dict(Counter(methods))
        stats.kept_after_cut = len(idx)
        return Replay(
            samples=self.samples.subset(idx),
            stats=stats,
            origin_t_s=self.origin_t_s[idx],
            api_lat=None if self.api_lat is None else self.api_lat[idx],
            api_lon=None if self.api_lon is None else self.api_lon[idx],
            api_methods=methods,
            tracks=None if self.tracks is None else [self.tracks[i] for i in idx],
        )


def voyage_reports(
    voyages: pl.DataFrame,
    files: dict[str, Path],
    *,
    split: str,
    read: Callable[[Path], pl.DataFrame] = read_traj,
    cleaning: CleaningConfig | None = None,
) -> Iterator[tuple[dict[str, Any], pl.DataFrame, np.ndarray, np.ndarray, np.ndarray]]:
    """Per voyage of ``split`` (by voyage index; sources without a file skipped): its row of
    ``voyages``, its raw reports as the file holds them (a minute either side of the voyage's
    span; rows without a position or time dropped) and its cleaned fixes (t_s, lat, lon), the
    judged replay's truth. ``read`` reads one file (tracktable by default; a dataset's own
    reader, :func:`training.data.prepare.manifest_reading`) and ``cleaning`` its rules."""
    chosen = voyages.filter(pl.col("split") == split).sort("voyage_idx")
    for source in chosen.get_column("source").unique().sort().to_list():
        if source not in files:
            continue
        raw_all = read(files[source])
        raw_all = raw_all.filter(
            pl.col("lat").is_not_null() & pl.col("lon").is_not_null() & pl.col("t_s").is_not_null()
        ).sort(["mmsi", "t_s"])
        fixes = clean(raw_all, cleaning).fixes
        for voy in chosen.filter(pl.col("source") == source).iter_rows(named=True):
            mmsi, lo, hi = int(voy["mmsi"]), int(voy["start_s"]), int(voy["end_s"])
            raw = raw_all.filter(
                (pl.col("mmsi") == mmsi) & (pl.col("t_s") >= lo - 60) & (pl.col("t_s") <= hi + 60)
            )
            keep = (fixes.mmsi == mmsi) & (fixes.t_s >= lo - 60) & (fixes.t_s <= hi + 60)
            yield voy, raw, fixes.t_s[keep].astype(np.float64), fixes.lat[keep], fixes.lon[keep]


def replay_samples(
    voyages: pl.DataFrame,
    files: dict[str, Path],
    *,
    split: str = "test",
    api_policy: ServingPolicy | None = None,
    window: WindowPolicy | None = None,
    keep_tracks: bool = False,
    report_interval_s: int = 0,
    emulate_sog: bool | str = False,
    read: Callable[[Path], pl.DataFrame] = read_traj,
    cleaning: CleaningConfig | None = None,
) -> Replay:
    """The judged protocol's samples for the voyages of ``split``.

    ``voyages`` is the dataset's ``voyages.parquet`` (source, mmsi, start_s, end_s, split);
    ``files`` maps a source (file stem) to its raw file, read with ``read`` and cleaned with
    ``cleaning`` (tracktable and the default rules unless given); with ``api_policy`` every sample
    also carries the answer of the API's forecasting under the deployed window rules (or under
    ``window``, to measure what another window setting costs). ``report_interval_s > 0`` replays
    only the first raw report of every such interval of a voyage (a transponder or a feed that
    reports less often, e.g. 720 s for 12-minute positions); continuity and truth still come from
    the full cleaned track. ``emulate_sog`` gives every replayed report a SOG/COG (tracktable
    has none), as a class A transponder's reported velocity stands in for the fixes' in the
    service: True (or ``"chord"``) the chord from the vessel's previous replayed report, a noisy
    and lagging proxy; ``"track"`` the cleaned track's central difference over two minutes
    (:func:`track_velocity`), closer to a GPS's SOG/COG.
    """
    stats = ReplayStats()
    rows: list[ReplaySample] = []
    groups: list[int] = []
    for voy, raw, clean_t, clean_lat, clean_lon in voyage_reports(
        voyages, files, split=split, read=read, cleaning=cleaning
    ):
        stats.voyages += 1
        if report_interval_s > 0:
            raw = thin_reports(raw, report_interval_s)
        if emulate_sog == "track":
            raw = track_velocity(raw, clean_t, clean_lat, clean_lon)
        elif emulate_sog:
            raw = chord_velocity(raw)
        stats.raw_reports += raw.height
        got = asyncio.run(
            replay_track(
                int(voy["mmsi"]),
                raw,
                clean_t,
                clean_lat,
                clean_lon,
                stats,
                api_policy=api_policy,
                window=window,
                keep_tracks=keep_tracks,
            )
        )
        if got:
            stats.voyages_with_samples += 1
        rows.extend(got)
        groups.extend([int(voy["voyage_idx"])] * len(got))
    stats.samples = len(rows)
    n = len(rows)

    def stack(values: list[np.ndarray], width: int) -> np.ndarray:
        return np.array(values, np.float64).reshape(n, width)

    samples = SampleSet(
        name="replay",
        hist_lat=stack([r.hist_lat for r in rows], HISTORY_STEPS + 1),
        hist_lon=stack([r.hist_lon for r in rows], HISTORY_STEPS + 1),
        sog_kn=np.array([r.sog_kn for r in rows], np.float64),
        cog_deg=np.array([r.cog_deg for r in rows], np.float64),
        true_lat=stack([r.true_lat for r in rows], MAX_HORIZON_H),
        true_lon=stack([r.true_lon for r in rows], MAX_HORIZON_H),
        groups=np.asarray(groups, np.int64),
        lead_lat=stack([r.lead_lat for r in rows], 4),  # type: ignore[misc]
        lead_lon=stack([r.lead_lon for r in rows], 4),  # type: ignore[misc]
        fine_lat=stack([r.fine_lat for r in rows], FINE_POINTS),  # type: ignore[misc]
        fine_lon=stack([r.fine_lon for r in rows], FINE_POINTS),  # type: ignore[misc]
    )
    api_lat = api_lon = None
    methods = None
    if api_policy is not None:
        api_lat = stack([r.api_lat for r in rows], MAX_HORIZON_H)  # type: ignore[misc]
        api_lon = stack([r.api_lon for r in rows], MAX_HORIZON_H)  # type: ignore[misc]
        methods = [str(r.api_method) for r in rows]
        for r in rows:
            stats.api_methods[str(r.api_method)] = stats.api_methods.get(str(r.api_method), 0) + 1
    return Replay(
        samples=samples,
        stats=stats,
        origin_t_s=np.array([r.origin_t_s for r in rows], np.float64),
        api_lat=api_lat,
        api_lon=api_lon,
        api_methods=methods,
        tracks=[r.track for r in rows] if keep_tracks else None,  # type: ignore[misc]
    )
