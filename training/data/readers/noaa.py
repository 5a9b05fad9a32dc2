"""NOAA MarineCadastre AIS CSV (the paper's format): plain, gzip or zip, columns found by name.

The layouts differ by year: 2022+ writes ``MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,...`` and 2020
writes ``BaseDateTime,LON,LAT,MMSI,...`` with ``TranscieverClass`` misspelt, an ``ETA`` column and
COG values below zero; numeric codes appear as ``70`` or ``70.0``. Columns are therefore looked up
by (case-insensitive) name, never by position. ``BaseDateTime`` carries no zone marker and is UTC.
Negative COG values are wrapped into [0, 360) (they are the same direction); every other value is
passed on unchanged for :mod:`training.data.cleaning` to judge.
"""

from __future__ import annotations

import gzip
import io
import zipfile
from pathlib import Path
from typing import Final

import polars as pl

from service.core.ais import NavigationStatus
from service.errors import DataFormatError
from training.data.readers.timeparse import epoch_s_from_text

#: Raw-report column -> accepted MarineCadastre header names (compared in lower case).
COLUMN_ALIASES: Final[dict[str, tuple[str, ...]]] = {
    "mmsi": ("mmsi",),
    "t_s": ("basedatetime", "base_date_time", "timestamp"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "longitude"),
    "sog_kn": ("sog",),
    "cog_deg": ("cog",),
    "heading_deg": ("heading",),
    "vessel_type": ("vesseltype", "vessel_type"),
    "nav_status": ("status", "navstatus", "nav_status"),
}
REQUIRED: Final = ("mmsi", "t_s", "lat", "lon")


def _open_csv_sources(path: Path) -> list[tuple[str, Path | bytes]]:
    """The CSV payloads of a file: the plain file itself (read by polars in place), its
    gunzipped bytes, or the bytes of each ``.csv`` in a zip."""
    name = path.name.lower()
    if name.endswith(".zip"):
        with zipfile.ZipFile(path) as archive:
            members = [m for m in archive.namelist() if m.lower().endswith(".csv")]
            if not members:
                raise DataFormatError(f"{path}: zip archive holds no .csv file")
            return [(member, archive.read(member)) for member in sorted(members)]
    if name.endswith(".gz"):
        with gzip.open(path, "rb") as handle:
            return [(path.name, handle.read())]
    return [(path.name, path)]


def _header(source: Path | bytes) -> list[str]:
    if isinstance(source, Path):
        with source.open("rb") as handle:
            first = handle.readline()
    else:
        first = source[: source.find(b"\n") if b"\n" in source else len(source)]
    return [c.strip().strip('"') for c in first.decode("utf-8-sig").rstrip("\r\n").split(",")]


def resolve_columns(header: list[str], origin: str) -> dict[str, str]:
    """Map raw-report columns to this file's header names; raises when a required one is missing."""
    lower = {name.lower(): name for name in header}
    found: dict[str, str] = {}
    for column, aliases in COLUMN_ALIASES.items():
        for alias in aliases:
            if alias in lower:
                found[column] = lower[alias]
                break
    missing = [c for c in REQUIRED if c not in found]
    if missing:
        raise DataFormatError(
            f"{origin}: no MarineCadastre column for {', '.join(missing)} in header {header}"
        )
    return found


_STATUS_BY_TEXT: Final = {s.name.lower().replace("_", " "): int(s) for s in NavigationStatus}


def _status_codes(text: pl.Series) -> pl.Series:
    """Navigational status codes from numbers (``5``, ``5.0``) or the old text labels."""
    numeric = text.cast(pl.Float64, strict=False)
    if numeric.null_count() > text.null_count():
        labels = (
            text.str.to_lowercase()
            .str.strip_chars()
            .replace_strict(_STATUS_BY_TEXT, default=None, return_dtype=pl.Float64)
        )
        numeric = numeric.fill_null(labels)
    return numeric.cast(pl.Int16, strict=False)


#: Types read directly by the CSV parser; text layouts that defeat them fall back to strings.
_TYPED: Final[dict[str, pl.DataType]] = {
    "mmsi": pl.Int64(),
    "t_s": pl.Utf8(),
    "lat": pl.Float64(),
    "lon": pl.Float64(),
    "sog_kn": pl.Float64(),
    "cog_deg": pl.Float64(),
    "heading_deg": pl.Float64(),
    "vessel_type": pl.Float64(),
    "nav_status": pl.Float64(),
}


def _frame_from_source(source: Path | bytes, origin: str) -> pl.DataFrame:
    found = resolve_columns(_header(source), origin)

    def read(types: dict[str, pl.DataType]) -> pl.DataFrame:
        return pl.read_csv(
            source if isinstance(source, Path) else io.BytesIO(source),
            columns=list(found.values()),
            schema_overrides={name: types[column] for column, name in found.items()},
            infer_schema=False,
        )

    try:
        raw = read(_TYPED)
    except pl.exceptions.PolarsError:
        # A value the typed parser rejects (text status labels, "1.0e8" MMSIs): read as text
        # and convert leniently, column by column.
        raw = read({column: pl.Utf8() for column in _TYPED})
    out: dict[str, pl.Series] = {}
    for column, name in found.items():
        text = raw.get_column(name)
        if column == "t_s":
            out[column] = epoch_s_from_text(text)
        elif column == "mmsi":
            out[column] = (
                text
                if text.dtype == pl.Int64
                else text.cast(pl.Float64, strict=False).cast(pl.Int64, strict=False)
            )
        elif column == "vessel_type":
            out[column] = text.cast(pl.Float64, strict=False).cast(pl.Int16, strict=False)
        elif column == "nav_status":
            out[column] = _status_codes(text)
        elif column == "cog_deg":
            cog = text.cast(pl.Float64, strict=False)
            out[column] = pl.select(
                pl.when((cog < 0.0) & (cog >= -360.0)).then(cog + 360.0).otherwise(cog)
            ).to_series()
        else:
            out[column] = text.cast(pl.Float64, strict=False)
    return pl.DataFrame([series.alias(column) for column, series in out.items()])


def read_noaa(path: Path) -> pl.DataFrame:
    """All rows of a MarineCadastre CSV (``.csv``, ``.csv.gz`` or ``.zip``) as raw reports."""
    path = Path(path)
    frames = [
        _frame_from_source(source, f"{path}:{member}") for member, source in _open_csv_sources(path)
    ]
    return frames[0] if len(frames) == 1 else pl.concat(frames, how="diagonal_relaxed")
