"""Raw NMEA 0183 AIS logs (``!AIVDM`` / ``!AIVDO`` and other talkers): position reports.

The decoding (pyais), the report times and the counts are :mod:`service.nmea`'s, shared with
``vts feed``; this module reads a log (plain or gzip) through it into raw reports. A log gives no
receive time, so a sentence without its own time (tag block ``c:``, USCG suffix, ``$PGHP``) has
none, and the cleaning stage counts it as ``time_missing``.

Ship types: a type 19 report keeps its own; every other report of a vessel takes the type of the
vessel's last static message (5, 24B) or type 19 in the log, so that the vessel-type filter
applies. A log without any ship type gives no ``vessel_type`` column (no type filter).
"""

from __future__ import annotations

import gzip
from pathlib import Path
from typing import Any

import polars as pl

from service.nmea import POSITION_TYPES, NmeaCounts, NmeaDecoder

__all__ = ["POSITION_TYPES", "NmeaCounts", "read_nmea", "read_nmea_with_counts"]

_SCHEMA: dict[str, Any] = {
    "mmsi": pl.Int64,
    "t_s": pl.Int64,
    "lat": pl.Float64,
    "lon": pl.Float64,
    "sog_kn": pl.Float64,
    "cog_deg": pl.Float64,
    "heading_deg": pl.Float64,
    "nav_status": pl.Int16,
    "vessel_type": pl.Int16,
}


def _lines(path: Path) -> list[bytes]:
    data = path.read_bytes()
    if path.name.endswith(".gz") or data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return data.splitlines()


def read_nmea_with_counts(path: Path) -> tuple[pl.DataFrame, NmeaCounts]:
    """Position reports of a log (plain or gzip) as raw reports, and what was skipped."""
    decoder = NmeaDecoder()
    columns: dict[str, list[Any]] = {name: [] for name in _SCHEMA}
    for line in _lines(Path(path)):
        report = decoder.decode_line(line)
        if report is None:
            continue
        columns["mmsi"].append(report.mmsi)
        columns["t_s"].append(report.t_s)
        columns["lat"].append(report.lat)
        columns["lon"].append(report.lon)
        columns["sog_kn"].append(report.sog_kn)
        columns["cog_deg"].append(report.cog_deg)
        columns["heading_deg"].append(report.heading_deg)
        columns["nav_status"].append(report.nav_status)
        columns["vessel_type"].append(report.vessel_type if report.msg_type == 19 else None)
    decoder.finish()
    frame = pl.DataFrame(columns, schema=_SCHEMA)
    types = decoder.ship_types
    if not types:
        return frame.drop("vessel_type"), decoder.counts  # no ship types: no type filter
    last = pl.DataFrame(
        {"mmsi": list(types), "static_type": list(types.values())},
        schema={"mmsi": pl.Int64, "static_type": pl.Int16},
    )
    frame = (
        frame.join(last, on="mmsi", how="left", maintain_order="left")
        .with_columns(pl.coalesce("vessel_type", "static_type").alias("vessel_type"))
        .drop("static_type")
    )
    return frame, decoder.counts


def read_nmea(path: Path) -> pl.DataFrame:
    """Position reports of an NMEA AIS log as raw reports (see :func:`read_nmea_with_counts`)."""
    return read_nmea_with_counts(path)[0]
