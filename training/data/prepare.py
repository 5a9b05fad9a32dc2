"""``vts prepare`` as a library: raw AIS files -> a dataset directory (see
:mod:`training.data.dataset`).

Files are processed one at a time (read, clean, filter, segment, resample, window), each file's
points written to a part file on disk, so memory is bounded by the largest input file, not by their
number. A file is one source (its stem). By default voyages end with their file; with
``join_files`` (``--join-files``, for consecutive daily files) each vessel's voyage still open at a
file's end is carried, already cleaned, into the next file, so a voyage can cross midnight. Once
all files are done, the voyage-level split is drawn, the part files are streamed into
``points.parquet`` and the directory is published atomically: it is written under a temporary name
next to ``out`` and ``out`` is then switched to it in one rename (``out`` is a symbolic link to the
latest release directory ``.<name>-<stamp>``), so a reader never sees a half-written dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import polars as pl

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H, STEP_S, VOYAGE_GAP_S
from service.core.model_card import sha256_file
from training.data.cleaning import DROP_REASONS, BBox, CleaningConfig, Fixes, clean
from training.data.dataset import (
    MANIFEST,
    POINTS,
    VOYAGES,
    WINDOWS_TEST,
    WINDOWS_TRAIN,
    Windows,
    make_windows,
)
from training.data.readers import ColumnMap, SourceKind, read_file, read_nmea_with_counts
from training.data.resampling import MINUTE_S, concat_ranges, resample
from training.data.voyages import long_voyages, segment_voyages
from training.provenance import code_revision

FORMAT: Final = "vts-dataset/1"
DEFAULT_SEED: Final = 20_240_601
POINT_COLUMNS: Final = (
    "voyage_idx",
    "voyage_id",
    "mmsi",
    "source",
    "t_s",
    "lat",
    "lon",
    "sog_kn",
    "cog_deg",
    "vessel_type",
    "nav_status",
)


@dataclass(frozen=True)
class PrepareConfig:
    """Everything that decides the content of a prepared dataset."""

    source: SourceKind
    inputs: tuple[Path, ...]
    cleaning: CleaningConfig = field(default_factory=CleaningConfig)
    max_gap_s: float = VOYAGE_GAP_S
    """Reports further apart split a voyage (the paper: 1 h)."""
    min_voyage_h: float = 12.0
    """Voyages shorter than this (first to last fix) are dropped (the paper: 12 h)."""
    test_fraction: float = 0.2
    """Share of voyages in the test split (the paper: 8:2)."""
    seed: int = DEFAULT_SEED
    """Seed of the voyage-level split."""
    column_map: ColumnMap | None = None
    """Columns of a generic CSV source."""
    group_rows: int = 2_000_000
    """A file with more raw rows is processed in groups of vessels of about this many rows."""
    join_files: bool = False
    """Let voyages run on from one input file into the next (consecutive daily NOAA files):
    each vessel's voyage still open at the end of a file is carried, cleaned, into the next one
    (memory: the open voyages). A voyage's source is then the file of its first fix."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the manifest."""
        return {
            "source": self.source,
            "cleaning": self.cleaning.to_dict(),
            "max_gap_s": self.max_gap_s,
            "min_voyage_h": self.min_voyage_h,
            "test_fraction": self.test_fraction,
            "seed": self.seed,
            "grid_s": MINUTE_S,
            "window": {
                "history_steps": HISTORY_STEPS,
                "max_horizon_h": MAX_HORIZON_H,
                "step_s": STEP_S,
                "offset_min": 0,
            },
            "column_map": None if self.column_map is None else self.column_map.__dict__,
            "join_files": self.join_files,
            "group_rows": self.group_rows,
        }


@dataclass
class FileStats:
    """What one input file contributed."""

    path: Path
    rows: int
    rows_kept: int
    voyages: int
    voyages_kept: int
    points: int
    read_s: float
    process_s: float


def source_name(path: Path) -> str:
    """The source a dataset names an input file by: its name up to the first dot."""
    return Path(path).name.split(".")[0]


def manifest_reading(
    manifest: dict[str, Any],
) -> tuple[Callable[[Path], pl.DataFrame], CleaningConfig]:
    """How ``vts prepare`` read and cleaned a dataset's inputs, from its manifest: a reader of
    one raw file and the cleaning rules, so the raw reports can be replayed as they were read."""
    conf = manifest.get("configuration") or {}
    kind = conf.get("source") or "tracktable"
    columns = conf.get("column_map")
    column_map = None if columns is None else ColumnMap(**columns)
    rules = dict(conf.get("cleaning") or {})
    if rules.get("vessel_types") is not None:
        rules["vessel_types"] = tuple(rules["vessel_types"])
    if rules.get("bbox") is not None:
        rules["bbox"] = BBox(*rules["bbox"])

    def read(path: Path) -> pl.DataFrame:
        return read_file(kind, path, column_map)

    return read, CleaningConfig(**rules)


def t_file_end_s(raw: pl.DataFrame) -> int:
    """Latest report time of a raw frame (epoch s), where the next file takes over."""
    latest = raw.get_column("t_s").max()
    return int(latest) if isinstance(latest, int) else 0


def _raw_frame(fixes: Fixes, columns: list[str]) -> pl.DataFrame:
    """Cleaned fixes back in the raw-report layout, with the columns the source had."""
    data: dict[str, Any] = {
        "mmsi": fixes.mmsi,
        "t_s": fixes.t_s,
        "lat": fixes.lat,
        "lon": fixes.lon,
        "sog_kn": fixes.sog_kn,
        "cog_deg": fixes.cog_deg,
        "heading_deg": fixes.heading_deg,
        "vessel_type": fixes.vessel_type,
        "nav_status": fixes.nav_status,
    }
    return pl.DataFrame({name: value for name, value in data.items() if name in columns})


def split_voyages(voyage_ids: list[str], test_fraction: float, seed: int) -> np.ndarray:
    """Boolean "is test" per voyage: a seeded permutation of the sorted ids, the first share test.

    The draw depends only on the set of ids and the seed, never on the order files were read in.
    """
    assert 0.0 <= test_fraction < 1.0, f"test_fraction must be in [0, 1), got {test_fraction}"
    n = len(voyage_ids)
    order = np.argsort(np.asarray(voyage_ids, dtype=object), kind="stable")
    perm = np.random.default_rng(seed).permutation(n)
    n_test = round(test_fraction * n)
    is_test = np.zeros(n, np.bool_)
    is_test[order[perm[:n_test]]] = True
    return is_test


def _publish(release: Path, out: Path) -> None:
    """Make ``out`` point at ``release`` in one atomic rename; keep one previous release."""
    link_tmp = out.parent / f".{out.name}.link-{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(release.name, link_tmp)
    previous: Path | None = None
    if out.is_symlink():
        previous = out.parent / os.readlink(out)
    elif out.exists():
        # A plain directory from elsewhere: move it aside (the only non-atomic moment).
        previous = out.parent / f".{out.name}-replaced-{time.strftime('%Y%m%dT%H%M%S')}"
        out.rename(previous)
    os.replace(link_tmp, out)
    keep = {release.name, previous.name if previous else ""}
    for old in out.parent.glob(f".{out.name}-*"):
        if old.name not in keep and old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)


def prepare(
    config: PrepareConfig, out: Path, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Build the dataset of ``config`` into ``out``; returns the manifest written there."""
    say = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    release = Path(tempfile.mkdtemp(prefix=f".{out.name}-{stamp}-", dir=out.parent))
    release.chmod(0o755)
    parts_dir = release / "_parts"
    parts_dir.mkdir()
    try:
        manifest = _build(config, release, parts_dir, say)
        shutil.rmtree(parts_dir)
        _publish(release, out)
    except BaseException:
        shutil.rmtree(release, ignore_errors=True)
        raise
    return manifest


def _build(
    config: PrepareConfig, release: Path, parts_dir: Path, say: Callable[[str], None]
) -> dict[str, Any]:
    drops: Counter[str] = Counter({reason: 0 for reason in DROP_REASONS})
    nulled: Counter[str] = Counter()
    voyage_rows: list[pl.DataFrame] = []
    windows_parts: list[Windows] = []
    part_paths: list[Path] = []
    stats: list[FileStats] = []
    inputs_meta: list[dict[str, Any]] = []
    n_files = len(config.inputs)
    next_idx = 0
    voyages_segmented = 0
    t_start = time.perf_counter()
    rows_total = 0
    n_points = 0
    digest = hashlib.sha256()
    sources = [source_name(p) for p in config.inputs]
    carry: pl.DataFrame | None = None
    carry_source = np.zeros(0, np.int32)
    for i, path in enumerate(config.inputs, start=1):
        path = Path(path)
        source = sources[i - 1]
        t0 = time.perf_counter()
        reader_counts: dict[str, int] | None = None
        if config.source == "nmea":
            raw, nmea_counts = read_nmea_with_counts(path)
            reader_counts = nmea_counts.to_dict()
        else:
            raw = read_file(config.source, path, config.column_map)
        t1 = time.perf_counter()
        n_new = raw.height
        source_of_row = np.full(n_new, i - 1, np.int32)
        if carry is not None:
            raw = pl.concat([carry, raw], how="diagonal_relaxed")
            source_of_row = np.concatenate([carry_source, source_of_row])
        columns = raw.columns
        # A large file is processed in groups of vessels (MMSI modulo the group count): every
        # rule works per vessel, so the result is the same, and the working memory is that of
        # one group.
        n_groups = max(1, -(-raw.height // config.group_rows))
        t_end_s = t_file_end_s(raw)
        carries: list[pl.DataFrame] = []
        carry_sources: list[np.ndarray] = []
        file_drops: Counter[str] = Counter()
        file_voyages = file_kept = file_points = 0
        for g in range(n_groups):
            if n_groups == 1:
                raw_g, source_g = raw, source_of_row
            else:
                in_group = (
                    (raw.get_column("mmsi").fill_null(0).abs() % n_groups == g)
                    .to_numpy()
                    .astype(np.bool_)
                )
                raw_g, source_g = raw.filter(pl.Series(in_group)), source_of_row[in_group]
            result = clean(raw_g, config.cleaning)
            del raw_g
            fixes = result.fixes
            fixes_source = source_g[result.rows]
            voyages = segment_voyages(fixes, config.max_gap_s)
            if config.join_files and i < n_files and len(fixes):
                still_open = voyages.open_at_end(t_end_s, config.max_gap_s)
                open_rows = concat_ranges(voyages.start[still_open], voyages.stop[still_open])
                carries.append(_raw_frame(fixes.take(open_rows), columns))
                carry_sources.append(fixes_source[open_rows])
                voyages = voyages.take(~still_open)
            kept = voyages.take(long_voyages(voyages, config.min_voyage_h))
            grid = resample(fixes, kept)
            file_drops.update(result.drops)
            nulled.update(result.nulled)
            file_voyages += len(voyages)
            file_kept += len(kept)
            file_points += len(grid)
            voyage_source = [sources[k] for k in fixes_source[kept.start].tolist()]
            ids = kept.ids(voyage_source)
            idx = np.arange(next_idx, next_idx + len(kept), dtype=np.int32)
            next_idx += len(kept)
            part = pl.DataFrame(
                {
                    "voyage_idx": idx[grid.voyage],
                    "voyage_id": pl.Series(ids, dtype=pl.Utf8).gather(grid.voyage),
                    "mmsi": kept.mmsi[grid.voyage],
                    "source": pl.Series(voyage_source, dtype=pl.Utf8).gather(grid.voyage),
                    "t_s": grid.t_s,
                    "lat": grid.lat,
                    "lon": grid.lon,
                    "sog_kn": grid.sog_kn,
                    "cog_deg": grid.cog_deg,
                    "vessel_type": grid.vessel_type,
                    "nav_status": grid.nav_status,
                }
            )
            for name in ("voyage_idx", "mmsi", "t_s", "lat", "lon", "sog_kn", "cog_deg"):
                digest.update(np.ascontiguousarray(part.get_column(name).to_numpy()).tobytes())
            n_points += part.height
            part_path = parts_dir / f"part-{i:05d}-{g:04d}.parquet"
            part.write_parquet(part_path)
            part_paths.append(part_path)
            windows_parts.append(make_windows(part))
            first_pt: np.ndarray | list[int] = (
                grid.t_s[np.concatenate(([0], np.cumsum(grid.n_points)[:-1]))] if len(kept) else []
            )
            voyage_rows.append(
                pl.DataFrame(
                    {
                        "voyage_idx": idx,
                        "voyage_id": pl.Series(ids, dtype=pl.Utf8),
                        "mmsi": kept.mmsi,
                        "source": pl.Series(voyage_source, dtype=pl.Utf8),
                        "start_s": np.asarray(first_pt, np.int64),
                        "end_s": np.asarray(first_pt, np.int64) + (grid.n_points - 1) * MINUTE_S,
                        "n_points": grid.n_points,
                        "n_fixes": kept.n_fixes,
                        "first_fix_s": kept.start_s,
                        "last_fix_s": kept.end_s,
                    },
                    schema_overrides={"voyage_idx": pl.Int32},
                )
            )
            # Free this group's arrays before the next is cut, so that one is held at a time.
            del result, fixes, voyages, kept, grid, part
        del raw
        carry = pl.concat(carries, how="diagonal_relaxed") if carries else None
        carry_source = np.concatenate(carry_sources) if carry_sources else carry_source[:0]
        t2 = time.perf_counter()
        drops.update(file_drops)
        dropped_here = sum(file_drops.values())
        voyages_segmented += file_voyages
        rows_total += n_new
        stats.append(
            FileStats(
                path=path,
                rows=n_new,
                rows_kept=n_new - dropped_here,
                voyages=file_voyages,
                voyages_kept=file_kept,
                points=file_points,
                read_s=t1 - t0,
                process_s=t2 - t1,
            )
        )
        inputs_meta.append(
            {
                "name": path.name,
                "source": source,
                "bytes": path.stat().st_size,
                "sha256": sha256_file(path),
                "rows": n_new,
                "rows_kept": n_new - dropped_here,
                "voyages": file_voyages,
                "voyages_kept": file_kept,
                "points": file_points,
                "vessel_groups": n_groups,
                **({"reader": reader_counts} if reader_counts is not None else {}),
            }
        )
        elapsed = time.perf_counter() - t_start
        say(
            f"prepare: file {i}/{n_files} {path.name}: {n_new:,} rows (read "
            f"{n_new / max(t1 - t0, 1e-9):,.0f} rows/s, clean+segment+resample "
            f"{n_new / max(t2 - t1, 1e-9):,.0f} rows/s); kept "
            f"{n_new - dropped_here:,} fixes, {file_kept}/{file_voyages} voyages >= "
            f"{config.min_voyage_h:g} h, {file_points:,} points; total {rows_total:,} rows in "
            f"{elapsed:.1f} s ({rows_total / max(elapsed, 1e-9):,.0f} rows/s)"
        )

    voyages_df = (
        pl.concat(voyage_rows)
        if voyage_rows
        else pl.DataFrame(schema={"voyage_idx": pl.Int32, "voyage_id": pl.Utf8})
    )
    is_test = split_voyages(
        voyages_df.get_column("voyage_id").to_list(), config.test_fraction, config.seed
    )
    split = np.where(is_test, "test", "train")
    voyages_df = voyages_df.with_columns(pl.Series("split", split, dtype=pl.Utf8)).select(
        "voyage_idx",
        "voyage_id",
        "mmsi",
        "source",
        "split",
        "start_s",
        "end_s",
        "n_points",
        "n_fixes",
        "first_fix_s",
        "last_fix_s",
    )
    voyages_df.write_parquet(release / VOYAGES)

    # Stream the parts into one file, adding the split; polars' streaming engine keeps the
    # memory to a few row groups whatever the number of parts.
    points_out = release / POINTS
    if part_paths:
        (
            pl.scan_parquet(part_paths)
            .with_columns(
                pl.col("voyage_idx")
                .replace_strict(
                    np.arange(split.size).tolist(), split.tolist(), return_dtype=pl.Utf8
                )
                .alias("split")
            )
            .select(*POINT_COLUMNS[:9], "split", *POINT_COLUMNS[9:])
            .sink_parquet(points_out, compression="zstd")
        )
    else:
        pl.DataFrame(
            schema={
                "voyage_idx": pl.Int32,
                "voyage_id": pl.Utf8,
                "mmsi": pl.Int64,
                "source": pl.Utf8,
                "t_s": pl.Int64,
                "lat": pl.Float64,
                "lon": pl.Float64,
                "sog_kn": pl.Float64,
                "cog_deg": pl.Float64,
                "split": pl.Utf8,
                "vessel_type": pl.Int16,
                "nav_status": pl.Int16,
            }
        ).write_parquet(points_out)
    digest.update("\n".join(voyages_df.get_column("voyage_id").to_list()).encode())
    digest.update("\n".join(split.tolist()).encode())

    windows = Windows.concat(windows_parts)
    test_mask = is_test[windows.voyage_idx] if len(windows) else np.zeros(0, np.bool_)
    train_w, test_w = windows.subset(~test_mask), windows.subset(test_mask)
    train_w.save(release / WINDOWS_TRAIN)
    test_w.save(release / WINDOWS_TEST)
    for w in (train_w, test_w):
        for arr in (w.lat, w.lon, w.t_s, w.voyage_idx):
            digest.update(np.ascontiguousarray(arr).tobytes())

    mmsi_kept = voyages_df.get_column("mmsi").unique() if voyages_df.height else pl.Series([])
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "code_revision": code_revision(),
        "vessels": int(mmsi_kept.len()),
        "voyages": int(voyages_df.height),
        "points": int(n_points),
        "train_voyages": int((~is_test).sum()),
        "test_voyages": int(is_test.sum()),
        "train_samples": len(train_w),
        "test_samples": len(test_w),
        "rows_read": int(sum(s.rows for s in stats)),
        "rows_kept": int(sum(s.rows for s in stats) - sum(drops.values())),
        "voyages_segmented": int(voyages_segmented),
        "voyages_too_short": int(voyages_segmented - voyages_df.height),
        "fixes_in_kept_voyages": int(voyages_df.get_column("n_fixes").sum())
        if voyages_df.height
        else 0,
        "drops": {reason: int(drops[reason]) for reason in DROP_REASONS},
        "nulled": {name: int(count) for name, count in sorted(nulled.items())},
        "configuration": config.to_dict(),
        "inputs": inputs_meta,
        "content_hash": "sha256:" + digest.hexdigest(),
        "files": {
            name: sha256_file(release / name)
            for name in (POINTS, VOYAGES, WINDOWS_TRAIN, WINDOWS_TEST)
        },
        "timing_s": {
            "read": round(sum(s.read_s for s in stats), 3),
            "clean_segment_resample": round(sum(s.process_s for s in stats), 3),
            "total": round(time.perf_counter() - t_start, 3),
        },
    }
    (release / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    say(
        f"prepare: {manifest['vessels']} vessels, {manifest['voyages']} voyages "
        f"({manifest['train_voyages']} train / {manifest['test_voyages']} test), "
        f"{manifest['points']:,} points, {manifest['train_samples']:,} train / "
        f"{manifest['test_samples']:,} test windows; content {manifest['content_hash'][:19]}..."
    )
    return manifest
