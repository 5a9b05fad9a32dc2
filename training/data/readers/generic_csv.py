"""Any CSV of AIS reports, with a column mapping (``mmsi=ship,timestamp=time,lat=y,lon=x``).

The mapping names, for each raw-report field, the file's column that holds it; ``mmsi``,
``timestamp``, ``lat`` and ``lon`` are required, ``sog``, ``cog``, ``heading``, ``vessel_type`` and
``nav_status`` optional. Timestamps are ISO 8601 text (naive means UTC; a format may be given) or
numbers of epoch seconds (values above 1e11 are read as milliseconds).
"""

from __future__ import annotations

import gzip
import io
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Final

import polars as pl

from service.errors import DataFormatError
from training.data.readers.timeparse import epoch_s_from_numbers, epoch_s_from_text

#: Mapping keys -> raw-report columns.
_TARGET: Final = {
    "mmsi": "mmsi",
    "timestamp": "t_s",
    "lat": "lat",
    "lon": "lon",
    "sog": "sog_kn",
    "cog": "cog_deg",
    "heading": "heading_deg",
    "vessel_type": "vessel_type",
    "nav_status": "nav_status",
}


@dataclass(frozen=True)
class ColumnMap:
    """Which column of the file holds each field; ``None`` means the file has no such field."""

    mmsi: str = "mmsi"
    timestamp: str = "timestamp"
    lat: str = "lat"
    lon: str = "lon"
    sog: str | None = None
    cog: str | None = None
    heading: str | None = None
    vessel_type: str | None = None
    nav_status: str | None = None
    time_format: str | None = None
    """chrono format of text timestamps; ``None`` tries the ISO 8601 layouts."""
    separator: str = ","

    @classmethod
    def parse(cls, spec: str, time_format: str | None = None, separator: str = ",") -> ColumnMap:
        """Build from ``"mmsi=MMSI,timestamp=time,lat=y,lon=x[,sog=speed,...]"``."""
        known = {f.name for f in fields(cls)} - {"time_format", "separator"}
        values: dict[str, str] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            key, sep, column = item.partition("=")
            key = key.strip()
            if not sep or key not in known or not column.strip():
                raise ValueError(
                    f"bad column mapping item {item!r}: expected FIELD=COLUMN with FIELD one of "
                    f"{', '.join(sorted(known))}"
                )
            values[key] = column.strip()
        return cls(**values, time_format=time_format, separator=separator)

    def columns(self) -> dict[str, str]:
        """Mapping key -> file column, for the fields the file has."""
        return {key: getattr(self, key) for key in _TARGET if getattr(self, key) is not None}


def read_generic_csv(path: Path, mapping: ColumnMap) -> pl.DataFrame:
    """All rows of a CSV (optionally ``.gz``) as raw reports, columns taken from ``mapping``."""
    path = Path(path)
    payload = gzip.decompress(path.read_bytes()) if path.name.endswith(".gz") else path.read_bytes()
    wanted = mapping.columns()
    header = pl.read_csv(io.BytesIO(payload), n_rows=0, separator=mapping.separator).columns
    missing = [column for column in wanted.values() if column not in header]
    if missing:
        raise DataFormatError(f"{path}: mapped columns {missing} not in header {header}")
    raw = pl.read_csv(
        io.BytesIO(payload),
        columns=sorted(set(wanted.values())),
        schema_overrides={c: pl.Utf8 for c in set(wanted.values())},
        infer_schema=False,
        separator=mapping.separator,
    )
    out: list[pl.Series] = []
    for key, column in wanted.items():
        text = raw.get_column(column)
        target = _TARGET[key]
        if key == "timestamp":
            numeric = text.cast(pl.Float64, strict=False)
            is_numeric = mapping.time_format is None and numeric.null_count() == text.null_count()
            series = (
                epoch_s_from_numbers(text)
                if is_numeric and text.len() > 0
                else epoch_s_from_text(text, mapping.time_format)
            )
        elif key == "mmsi":
            series = text.cast(pl.Float64, strict=False).cast(pl.Int64, strict=False)
        elif key in ("vessel_type", "nav_status"):
            series = text.cast(pl.Float64, strict=False).cast(pl.Int16, strict=False)
        else:
            series = text.cast(pl.Float64, strict=False)
        out.append(series.alias(target))
    return pl.DataFrame(out)
