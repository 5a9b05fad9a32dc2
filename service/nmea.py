"""NMEA 0183 AIS (``!AIVDM`` / ``!AIVDO`` and other talkers) to position reports, decoded by pyais.

One decoder for both halves: the offline reader (:mod:`training.data.readers.nmea`) feeds it a
log's lines, ``vts feed`` (:mod:`service.feed`) the lines of a live stream. pyais parses the
sentences, tag blocks and ``$PGHP`` lines and decodes the payloads; this module assembles
multi-part messages (so that broken ones are counted), picks the report time and keeps the counts.

Decoded into reports: message types 1, 2, 3 (class A position), 18 (class B), 19 (class B extended,
which also carries the ship type) and 27 (long-range). Ship types come from types 5, 19 and 24
part B. Multi-part messages are joined by (part count, sequential id, channel), parts in order.

Report times, in this order: an NMEA 4 tag block ``\\s:...,c:<epoch>*hh\\`` (seconds, or
milliseconds when the number is that large); a USCG receiver suffix after the checksum
(``,r<station>,<epoch>``); the ``$PGHP`` line (Gatehouse) right before the sentence, as in the
Danish Maritime Authority logs; else the receive time the caller passes (``None`` offline: the
cleaning stage counts it as ``time_missing``). A multi-part message takes its first part's time.

Nothing in a stream stops the decoder: bad checksums, malformed fields, undecodable payloads
(characters outside the 6-bit armour, too few bits for the type) and incomplete multi-part
messages are counted in :class:`NmeaCounts` and skipped. "Not available" values (lat 91, lon 181,
SOG 102.3, COG 360, heading 511) are passed on for the cleaning stage or the API to judge.
"""

from __future__ import annotations

import calendar
import re
from dataclasses import asdict, dataclass, field
from typing import Final

from pyais.exceptions import AISBaseException
from pyais.messages import AISSentence, GatehouseSentence, NMEASentenceFactory, TagBlock
from pyais.util import compute_checksum

#: Message types decoded into position reports.
POSITION_TYPES: Final = frozenset({1, 2, 3, 18, 19, 27})
#: Message types that carry the ship type.
STATIC_TYPES: Final = frozenset({5, 24})
#: Bits a message of each type needs for the fields read here (shorter: undecodable).
MIN_BITS: Final = {1: 143, 2: 143, 3: 143, 18: 139, 19: 271, 27: 94, 5: 240, 24: 48}
#: First bit of the 8-bit ship-and-cargo type in types 5, 19 and 24 part B.
_SHIP_TYPE_BIT: Final = {5: 232, 19: 263, 24: 40}
#: The 6-bit payload armour: ASCII 48-87 and 96-119.
_ARMOUR: Final = re.compile(rb"[0-W`-w]*")
#: A tag block ``c:`` above this is in milliseconds (1e11 s is the year 5138).
_MS_EPOCH: Final = 100_000_000_000
#: Most multi-part messages awaiting their next part (a stream of broken ones cannot grow it).
MAX_PENDING: Final = 4096
#: A part waiting longer than this (receive time, live streams) counts as incomplete.
MULTIPART_TIMEOUT_S: Final = 10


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
    """Position reports for which the stream gives no time (and the caller no receive time)."""

    def to_dict(self) -> dict[str, int]:
        """Plain form for the manifest and the feed's progress line."""
        return asdict(self)


@dataclass(frozen=True, slots=True)
class NmeaPosition:
    """One decoded position report; raw values, sentinels included (see the module docstring)."""

    msg_type: int
    mmsi: int
    t_s: int | None
    """Report time, epoch s: the sentence's own, else the receive time, else None."""
    lat: float
    lon: float
    sog_kn: float | None
    cog_deg: float | None
    heading_deg: float | None
    nav_status: int | None
    vessel_type: int | None
    """Ship type from this message (type 19) or an earlier static message of the vessel."""
    time_source: str
    """``tag_block``, ``uscg``, ``pghp``, ``received`` or ``none``."""


def time_from_tag_block(tag: bytes) -> int | None:
    """Epoch s of a tag block's ``c:`` field (pyais parses the block)."""
    block = TagBlock(tag)
    try:
        block.init()
        value = block.receiver_timestamp
    except (AISBaseException, ValueError, IndexError):
        return None
    if value is None:
        return None
    text = value.strip()
    if not text.lstrip("-").isdigit():
        return None
    epoch = int(text)
    return epoch // 1000 if epoch > _MS_EPOCH else epoch


def time_from_suffix(suffix: bytes) -> int | None:
    """USCG-style ``,r<station>,<epoch>[,...]`` after the checksum."""
    fields = suffix.split(b",")
    for k, item in enumerate(fields):
        if item.startswith(b"r") and k + 1 < len(fields):
            candidate = fields[k + 1].strip()
            if candidate.isdigit() and 9 <= len(candidate) <= 10:
                return int(candidate)
    return None


def time_from_pghp(line: bytes) -> int | None:
    """Epoch s (whole seconds) of ``$PGHP,1,<yyyy>,<mm>,<dd>,<hh>,<mi>,<ss>,<ms>,...``."""
    try:
        sentence = NMEASentenceFactory.produce(line)
    except (AISBaseException, ValueError, IndexError):
        return None
    if not isinstance(sentence, GatehouseSentence):
        return None
    return calendar.timegm(sentence.timestamp.timetuple())


def _checksum_ok(sentence: bytes) -> bool:
    star = sentence.rfind(b"*")
    if star < 1 or len(sentence) < star + 3:
        return False
    try:
        return compute_checksum(sentence) == int(sentence[star + 1 : star + 3], 16)
    except ValueError:
        return False


def _is_ais(line: bytes) -> bool:
    return line[:1] == b"!" and line[3:6] in (b"VDM", b"VDO")


@dataclass
class _Pending:
    next_part: int
    parts: list[AISSentence]
    t_s: int | None
    time_source: str
    received_s: int | None


@dataclass
class NmeaDecoder:
    """Stateful line-by-line decoder (``$PGHP`` times, multi-part messages, ship types).

    ``decode_line(line, received_s)`` returns the position reports the line completes (none, or
    one); :meth:`finish` counts the parts still waiting at the end of a log.
    """

    counts: NmeaCounts = field(default_factory=NmeaCounts)
    ship_types: dict[int, int] = field(default_factory=dict)
    """MMSI -> ship type, from every static message (and type 19) seen so far."""
    _pending: dict[tuple[int, int | None, str], _Pending] = field(default_factory=dict)
    _pghp_line: bytes | None = None

    def decode_line(
        self, raw_line: bytes | str, received_s: int | None = None
    ) -> NmeaPosition | None:
        """Decode one line of a log or stream; the report it completes, if any."""
        counts = self.counts
        counts.lines += 1
        line = raw_line.encode("latin-1") if isinstance(raw_line, str) else raw_line
        line = line.strip()
        tag = b""
        if line[:1] == b"\\":
            end = line.find(b"\\", 1)
            if end < 0:
                counts.other_lines += 1
                return None
            tag, line = line[1:end], line[end + 1 :]
        if not _is_ais(line):
            if line.startswith(b"$PGHP"):
                self._pghp_line = line  # parsed only if the next sentence needs its time
            counts.other_lines += 1
            return None
        counts.sentences += 1
        star = line.rfind(b"*")
        sentence, suffix = (line[: star + 3], line[star + 3 :]) if star > 0 else (line, b"")
        pghp_line, self._pghp_line = self._pghp_line, None
        if not _checksum_ok(sentence):
            counts.bad_checksum += 1
            return None
        t_s, source = (time_from_tag_block(tag) if tag else None), "tag_block"
        if t_s is None:
            t_s, source = time_from_suffix(suffix) if suffix else None, "uscg"
        if t_s is None and pghp_line is not None:
            t_s, source = time_from_pghp(pghp_line), "pghp"
        if t_s is None:
            t_s, source = received_s, "received" if received_s is not None else "none"
        try:
            parsed = NMEASentenceFactory.produce(sentence)
        except (AISBaseException, ValueError, IndexError):
            counts.malformed += 1
            return None
        if not isinstance(parsed, AISSentence):  # pragma: no cover - _is_ais said it was
            counts.malformed += 1
            return None
        if received_s is not None and self._pending:
            self._expire(received_s - MULTIPART_TIMEOUT_S)
        if parsed.frag_cnt == 1:
            return self._finish(parsed, t_s, source)
        return self._part(parsed, t_s, source, received_s)

    def _expire(self, before_s: int) -> None:
        """Parts received before ``before_s`` will not be completed: count them (live streams)."""
        while self._pending:
            oldest = next(iter(self._pending))
            received = self._pending[oldest].received_s
            if received is None or received >= before_s:
                return
            self.counts.incomplete_multipart += len(self._pending.pop(oldest).parts)

    def _part(
        self, part: AISSentence, t_s: int | None, source: str, received_s: int | None
    ) -> NmeaPosition | None:
        counts = self.counts
        key = (part.frag_cnt, part.seq_id, part.channel)
        waiting = self._pending.get(key)
        if part.frag_num == 1:
            if waiting is not None:  # a new message under the same key: the old one is broken
                counts.incomplete_multipart += len(self._pending.pop(key).parts)
            elif len(self._pending) >= MAX_PENDING:
                oldest = next(iter(self._pending))
                counts.incomplete_multipart += len(self._pending.pop(oldest).parts)
            self._pending[key] = _Pending(2, [part], t_s, source, received_s)
            return None
        if waiting is None or waiting.next_part != part.frag_num:
            counts.incomplete_multipart += 1
            if waiting is not None:
                counts.incomplete_multipart += len(self._pending.pop(key).parts)
            return None
        waiting.parts.append(part)
        if part.frag_num < part.frag_cnt:
            waiting.next_part += 1
            return None
        del self._pending[key]
        whole = AISSentence.assemble_from_iterable(waiting.parts)
        return self._finish(whole, waiting.t_s, waiting.time_source)

    def _finish(self, message: AISSentence, t_s: int | None, source: str) -> NmeaPosition | None:
        counts = self.counts
        counts.messages += 1
        payload = message.payload
        nbits = len(message.bv)
        if not payload or nbits < 6 or not _ARMOUR.fullmatch(payload):
            counts.undecodable += 1
            return None
        kind = message.ais_id
        if kind not in POSITION_TYPES and kind not in STATIC_TYPES:
            counts.other_types += 1
            return None
        if nbits < MIN_BITS[kind]:
            counts.undecodable += 1
            return None
        bits = message.bv
        if kind in STATIC_TYPES:
            # The ship type is read as the raw 8-bit code: pyais's ShipType enum maps the reserved
            # codes (e.g. 15, 39) to 0, which would lose the vessel-type filter's input.
            if kind == 24 and bits.get(38, 2) != 1:
                counts.other_types += 1  # part A (name) or an invalid part number
                return None
            counts.static_reports += 1
            self.ship_types[bits.get(8, 30)] = bits.get(_SHIP_TYPE_BIT[kind], 8)
            return None
        try:
            decoded = message.decode()
        except (AISBaseException, ValueError, IndexError, KeyError):
            counts.undecodable += 1
            return None
        mmsi = int(decoded.mmsi)
        if kind == 19:
            self.ship_types[mmsi] = bits.get(_SHIP_TYPE_BIT[19], 8)
        return self._position(decoded, kind, mmsi, t_s, source)

    def _position(
        self, decoded: object, kind: int, mmsi: int, t_s: int | None, source: str
    ) -> NmeaPosition:
        counts = self.counts
        counts.position_reports += 1
        if t_s is None:
            counts.no_timestamp += 1
        speed = getattr(decoded, "speed", None)
        course = getattr(decoded, "course", None)
        heading = getattr(decoded, "heading", None)
        status = getattr(decoded, "status", None)
        sog: float | None
        cog: float | None
        if kind == 27:
            # Long range: SOG in knots (63: not available), COG in degrees (511: not available).
            sog = 102.3 if speed is None or speed == 63 else float(speed)
            cog = 360.0 if course is None or course == 511 else float(course)
            heading = 511
        else:
            sog = None if speed is None else float(speed)
            cog = None if course is None else float(course)
        return NmeaPosition(
            msg_type=kind,
            mmsi=mmsi,
            t_s=t_s,
            lat=float(getattr(decoded, "lat", 91.0)),
            lon=float(getattr(decoded, "lon", 181.0)),
            sog_kn=sog,
            cog_deg=cog,
            heading_deg=None if heading is None else float(heading),
            nav_status=None if kind in (18, 19) or status is None else int(status),
            vessel_type=self.ship_types.get(mmsi),
            time_source=source,
        )

    def finish(self) -> None:
        """End of a log: the parts still waiting for the rest of their message are incomplete."""
        self.counts.incomplete_multipart += sum(len(p.parts) for p in self._pending.values())
        self._pending.clear()
