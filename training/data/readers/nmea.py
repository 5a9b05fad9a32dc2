"""Raw NMEA 0183 AIS logs (``!AIVDM`` / ``!AIVDO`` and other talkers): position reports.

Decodes ITU-R M.1371 message types 1, 2, 3 (class A position), 18 (class B position), 19 (class B
extended position, which also carries the ship type) and 27 (long-range position), and reads the
ship type from the static messages 5 and 24 (part B) so that the vessel-type filter applies.
Multi-part messages are joined by (part count, sequential id, channel).

Report times come from, in this order: an NMEA 4 tag block ``\\s:...,c:<epoch>*hh\\``; a USCG
receiver suffix after the checksum (``,r<station>,<epoch>``); the ``$PGHP`` line (Gatehouse) that
precedes a sentence in the Danish Maritime Authority logs. A sentence with none of these has no
time (the cleaning stage counts it as ``time_missing``).

Nothing in a log stops the reader: sentences with a bad checksum, malformed fields, undecodable
payloads (characters outside the 6-bit armour, too few bits) and incomplete multi-part messages
are counted in :class:`NmeaCounts` and skipped. "Not available" values (lat 91, lon 181, SOG
102.3, COG 360, heading 511) are passed on for the cleaning stage to count.
"""

from __future__ import annotations

import gzip
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import polars as pl

#: Message types decoded into position rows.
POSITION_TYPES: Final = frozenset({1, 2, 3, 18, 19, 27})
#: Bits a message of each type needs for the fields read here.
_MIN_BITS: Final = {1: 143, 2: 143, 3: 143, 18: 139, 19: 271, 27: 94, 5: 240, 24: 48}


@dataclass
class NmeaCounts:
    """What a log held, line by line and message by message."""

    lines: int = 0
    other_lines: int = 0
    """Comments, other NMEA sentences ($GPGSA, $PGHP), bare tag blocks, blank lines."""
    sentences: int = 0
    """AIS sentences (!--VDM / !--VDO) seen."""
    bad_checksum: int = 0
    malformed: int = 0
    """AIS sentences whose fields cannot be parsed (count, number, fill bits)."""
    incomplete_multipart: int = 0
    """Parts of multi-part messages whose other parts never arrived (or arrived out of order)."""
    messages: int = 0
    """Complete messages (one or more sentences each)."""
    undecodable: int = 0
    """Messages with characters outside the 6-bit armour or too few bits for their type."""
    position_reports: int = 0
    static_reports: int = 0
    """Types 5 and 24B (ship type)."""
    other_types: int = 0
    no_timestamp: int = 0
    """Position reports for which the log gives no time."""

    def to_dict(self) -> dict[str, int]:
        """Plain form for the manifest."""
        return asdict(self)


def _checksum_ok(sentence: str) -> bool:
    star = sentence.rfind("*")
    if star < 1 or len(sentence) < star + 3:
        return False
    value = 0
    for ch in sentence[1:star]:
        value ^= ord(ch)
    try:
        return value == int(sentence[star + 1 : star + 3], 16)
    except ValueError:
        return False


def _armour_bits(payload: str, fill: int) -> tuple[int, int] | None:
    """The payload as one integer and its bit count; None for a character outside the armour."""
    value = 0
    for ch in payload:
        code = ord(ch) - 48
        if code < 0 or code > 71 or 39 < code < 48:
            return None
        if code > 40:
            code -= 8
        value = (value << 6) | code
    nbits = 6 * len(payload) - fill
    if nbits <= 0:
        return None
    return value >> fill, nbits


def _bits(value: int, nbits: int, start: int, length: int, signed: bool = False) -> int:
    out = (value >> (nbits - start - length)) & ((1 << length) - 1)
    if signed and out >> (length - 1):
        out -= 1 << length
    return out


def _time_from_tag_block(tag: str) -> int | None:
    body = tag.split("*", 1)[0]
    for item in body.split(","):
        key, _, val = item.partition(":")
        if key == "c" and val.strip().lstrip("-").isdigit():
            epoch = int(val)
            return epoch // 1000 if epoch > 100_000_000_000 else epoch
    return None


def _time_from_suffix(suffix: str) -> int | None:
    """USCG-style ``,r<station>,<epoch>[,...]`` after the checksum."""
    fields = suffix.split(",")
    for k, item in enumerate(fields):
        if item.startswith("r") and k + 1 < len(fields):
            candidate = fields[k + 1].strip()
            if candidate.isdigit() and 9 <= len(candidate) <= 10:
                return int(candidate)
    return None


def _time_from_pghp(line: str) -> int | None:
    """Epoch s of ``$PGHP,1,<yyyy>,<mm>,<dd>,<hh>,<mi>,<ss>,<ms>,...``."""
    import calendar

    fields = line.split(",")
    try:
        y, mo, d, h, mi, s = (int(x) for x in fields[2:8])
        return calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0))
    except (ValueError, IndexError, OverflowError):
        return None


def _decode(value: int, nbits: int, kind: int) -> dict[str, Any] | None:
    """Fields of a position message (types 1-3, 18, 19, 27); None if too short."""
    if nbits < _MIN_BITS[kind]:
        return None
    mmsi = _bits(value, nbits, 8, 30)
    if kind in (1, 2, 3):
        return {
            "mmsi": mmsi,
            "nav_status": _bits(value, nbits, 38, 4),
            "sog_kn": _bits(value, nbits, 50, 10) / 10.0,
            "lon": _bits(value, nbits, 61, 28, signed=True) / 600_000.0,
            "lat": _bits(value, nbits, 89, 27, signed=True) / 600_000.0,
            "cog_deg": _bits(value, nbits, 116, 12) / 10.0,
            "heading_deg": float(_bits(value, nbits, 128, 9)),
            "vessel_type": None,
        }
    if kind in (18, 19):
        return {
            "mmsi": mmsi,
            "nav_status": None,
            "sog_kn": _bits(value, nbits, 46, 10) / 10.0,
            "lon": _bits(value, nbits, 57, 28, signed=True) / 600_000.0,
            "lat": _bits(value, nbits, 85, 27, signed=True) / 600_000.0,
            "cog_deg": _bits(value, nbits, 112, 12) / 10.0,
            "heading_deg": float(_bits(value, nbits, 124, 9)),
            "vessel_type": _bits(value, nbits, 263, 8) if kind == 19 else None,
        }
    # Type 27: positions in 1/10 minute, SOG in knots, COG in degrees (63 and 511: not available).
    lon_raw = _bits(value, nbits, 44, 18, signed=True)
    lat_raw = _bits(value, nbits, 62, 17, signed=True)
    sog_raw = _bits(value, nbits, 79, 6)
    cog_raw = _bits(value, nbits, 85, 9)
    return {
        "mmsi": mmsi,
        "nav_status": _bits(value, nbits, 40, 4),
        "sog_kn": 102.3 if sog_raw == 63 else float(sog_raw),
        "lon": lon_raw / 600.0,
        "lat": lat_raw / 600.0,
        "cog_deg": 360.0 if cog_raw == 511 else float(cog_raw),
        "heading_deg": 511.0,
        "vessel_type": None,
    }


def _static_type(value: int, nbits: int, kind: int) -> tuple[int, int] | None:
    """(mmsi, ship type) from type 5 or type 24 part B; None otherwise."""
    if nbits < _MIN_BITS[kind]:
        return None
    mmsi = _bits(value, nbits, 8, 30)
    if kind == 5:
        return mmsi, _bits(value, nbits, 232, 8)
    if _bits(value, nbits, 38, 2) == 1:
        return mmsi, _bits(value, nbits, 40, 8)
    return None


def _lines(path: Path) -> list[str]:
    data = path.read_bytes()
    if path.name.endswith(".gz") or data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return data.decode("latin-1").splitlines()


def read_nmea_with_counts(path: Path) -> tuple[pl.DataFrame, NmeaCounts]:
    """Position reports of a log (plain or gzip) as raw reports, and what was skipped."""
    path = Path(path)
    counts = NmeaCounts()
    rows: list[dict[str, Any]] = []
    static: dict[int, int] = {}
    pending: dict[tuple[int, str, str], tuple[int, list[str], int, int | None]] = {}
    pghp_time: int | None = None

    def finish(payload: str, fill: int, t_s: int | None) -> None:
        counts.messages += 1
        decoded = _armour_bits(payload, fill)
        if decoded is None:
            counts.undecodable += 1
            return
        value, nbits = decoded
        if nbits < 6:
            counts.undecodable += 1
            return
        kind = _bits(value, nbits, 0, 6)
        if kind in POSITION_TYPES:
            fields = _decode(value, nbits, kind)
            if fields is None:
                counts.undecodable += 1
                return
            counts.position_reports += 1
            if t_s is None:
                counts.no_timestamp += 1
            fields["t_s"] = t_s
            rows.append(fields)
            if fields["vessel_type"] is not None:
                static[fields["mmsi"]] = fields["vessel_type"]
        elif kind in (5, 24):
            found = _static_type(value, nbits, kind)
            if found is None:
                counts.undecodable += 1 if nbits < _MIN_BITS[kind] else 0
                counts.other_types += 0 if nbits < _MIN_BITS[kind] else 1
                return
            counts.static_reports += 1
            static[found[0]] = found[1]
        else:
            counts.other_types += 1

    for raw_line in _lines(path):
        counts.lines += 1
        line = raw_line.strip()
        t_tag: int | None = None
        if line.startswith("\\"):
            end = line.find("\\", 1)
            if end < 0:
                counts.other_lines += 1
                continue
            t_tag = _time_from_tag_block(line[1:end])
            line = line[end + 1 :]
        if not line.startswith("!") or line[3:6] not in ("VDM", "VDO"):
            if line.startswith("$PGHP"):
                pghp_time = _time_from_pghp(line)
            counts.other_lines += 1
            continue
        counts.sentences += 1
        star = line.rfind("*")
        sentence, suffix = (line[: star + 3], line[star + 3 :]) if star > 0 else (line, "")
        if not _checksum_ok(sentence):
            counts.bad_checksum += 1
            pghp_time = None
            continue
        t_s = t_tag if t_tag is not None else _time_from_suffix(suffix)
        if t_s is None:
            t_s = pghp_time
        pghp_time = None
        fields = sentence[:star].split(",")
        try:
            n_parts, part = int(fields[1]), int(fields[2])
            seq, channel, payload = fields[3], fields[4], fields[5]
            fill = int(fields[6]) if len(fields) > 6 and fields[6] else 0
        except (ValueError, IndexError):
            counts.malformed += 1
            continue
        if not 1 <= part <= n_parts or not 0 <= fill <= 5:
            counts.malformed += 1
            continue
        if n_parts == 1:
            finish(payload, fill, t_s)
            continue
        key = (n_parts, seq, channel)
        if part == 1:
            if key in pending:
                counts.incomplete_multipart += len(pending[key][1])
            pending[key] = (2, [payload], fill, t_s)
            continue
        if key not in pending or pending[key][0] != part:
            counts.incomplete_multipart += 1 + (len(pending.pop(key)[1]) if key in pending else 0)
            continue
        _, parts, _, t_first = pending[key]
        parts.append(payload)
        if part == n_parts:
            del pending[key]
            finish("".join(parts), fill, t_first)
        else:
            pending[key] = (part + 1, parts, fill, t_first)
    counts.incomplete_multipart += sum(len(p[1]) for p in pending.values())

    schema: dict[str, Any] = {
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
    frame = pl.DataFrame(rows, schema=schema) if rows else pl.DataFrame(schema=schema)
    if static:
        types = pl.DataFrame(
            {"mmsi": list(static), "static_type": list(static.values())},
            schema={"mmsi": pl.Int64, "static_type": pl.Int16},
        )
        frame = (
            frame.join(types, on="mmsi", how="left", maintain_order="left")
            .with_columns(pl.coalesce("vessel_type", "static_type").alias("vessel_type"))
            .drop("static_type")
        )
    else:
        frame = frame.drop("vessel_type")  # the log carries no ship types: no type filter
    return frame, counts


def read_nmea(path: Path) -> pl.DataFrame:
    """Position reports of an NMEA AIS log as raw reports (see :func:`read_nmea_with_counts`)."""
    return read_nmea_with_counts(path)[0]
