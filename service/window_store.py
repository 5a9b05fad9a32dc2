"""Per-MMSI rolling windows of accepted fixes: the store protocol, an in-process and a Redis store.

Both stores behave the same (one contract test suite runs against both):

- The window of a vessel holds its fixes from the last ``window_s`` seconds, measured back from its
  **latest report time** (not the server clock), so recorded traffic replays correctly, plus the
  last fix before that (so the position at exactly ``latest - window_s`` can be interpolated and a
  vessel tracked for the whole window has its full history).
- Memory per vessel is bounded: the window keeps the latest fix of each ``resolution_s`` slot of
  time (``floor(t / resolution_s)``), so the vessel's latest fix is always kept exactly and at most
  ``window_s / resolution_s + 2`` fixes are held. The fixes after ``latest - window_s`` do not
  depend on arrival order. The one at or before it can: a late report older than the window
  start is kept as that fix when no stored fix lies between it and the start, and a later
  report of its own slot can then supersede it, so out of order the window may start from an
  earlier fix than in time order, or up to one slot after ``latest - window_s`` (found by the
  property test: about 1 in 150 random shuffles of up to 80 reports; bounded memory cannot
  keep every candidate for a slot that may still fill).
- Fixes are applied in the order given. Per fix, in this order: ``too_old`` (before the window
  and not needed for its start), ``duplicate`` (same second, same position: several receivers
  heard one message; harmless), ``conflict`` (same second, another position), ``jump`` (implies
  more than 30 kn to the stored fix just before or just after it in time, within 1 h),
  ``course_flip`` (COG turns over 90 deg within 10 s of a neighbour), ``superseded`` (a later
  fix of the same slot is already kept), else ``stored``.
- A vessel not heard for ``ttl_s`` seconds of server time is forgotten.

The Redis store keeps one string per vessel, its window's packed 21-byte records in time order
(one per stored fix, so reading a window is one ``GET``), under a key hash-tagged with the MMSI
(``{prefix}:{<mmsi>}:w``), which puts all of a vessel's keys in one Redis Cluster slot. An ingest
batch is one pipeline (one round trip): one ``EVALSHA`` of the registered window script per up to
SCRIPT_VESSELS vessels plus one ``ZADD`` to the vessel index. On **Redis Cluster**
(``VTS_REDIS_CLUSTER``, a ``RedisCluster`` client) the keys of one script call must share a hash
slot, so the multi-vessel calls of ingest and the forecast cache take the vessels of one slot each
(:meth:`RedisWindowStore.script_groups`: one vessel per call, nearly always, at 16,384 slots), and
the cluster client sends each node its calls in one round trip; the vessel index is a key of its
own, written by its own command, as on a plain Redis.
Beside the window, a small hash ``{prefix}:{<mmsi>}:f`` holds the window's generation (field
``g``, incremented by the script whenever it stores a fix, in the same atomic step) and the
forecasts cached for it (:mod:`service.forecast_cache`); it expires with the window. With the
default 300 s slots a 10 h window holds at most 122 records (2.5 KiB). Until 2026-12-25 the
window was a sorted set of the same records (score = report second); such a window is still read
as it is, and the vessel's next ingest call rewrites it as the string, so an upgrade loses no
history. The string took the Redis CPU of a window's read from about 44 to 8-11 us, of a
report in the latest fix's slot from 38 to 16 us and of one in a new slot from 34 to 30 us, and
the memory from 3.8 to 3.3 KB (``benchmarks/bench_window_reads.py``,
``reports/bench-window-reads/``): the sorted set's ``ZRANGE`` turned 121 members into Lua
strings, and its targeted updates took about nine commands per report.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import struct
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import redis.asyncio as aioredis
from redis.asyncio.cluster import RedisCluster
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.crc import key_slot
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import NoScriptError, RedisClusterException, RedisError
from redis.exceptions import TimeoutError as RedisTimeoutError

from service.core.ais import (
    COURSE_FLIP_WINDOW_S,
    MAX_COURSE_CHANGE_DEG,
    MAX_SOG_KN,
    METERS_PER_NM,
    VOYAGE_GAP_S,
)
from service.core.geodesy import EARTH_RADIUS_KM, FloatArray
from service.errors import StoreUnavailableError
from service.report_validation import (
    DEG_SCALE,
    TENTHS,
    Fix,
    course_flip_message,
    implied_speed_message,
)

#: Packed record of one fix (little-endian, 21 bytes): t_s u32, lat e7 i32, lon e7 i32,
#: sog 0.1 kn u16, cog 0.1 deg u16, heading deg u16, vessel_type u16, nav_status u8.
RECORD_FORMAT: Final = "<IiiHHHHB"
RECORD_SIZE: Final = struct.calcsize(RECORD_FORMAT)
RECORD_DTYPE: Final = np.dtype(
    [
        ("t_s", "<u4"),
        ("lat_e7", "<i4"),
        ("lon_e7", "<i4"),
        ("sog_d", "<u2"),
        ("cog_d", "<u2"),
        ("heading", "<u2"),
        ("vessel_type", "<u2"),
        ("nav_status", "u1"),
    ]
)
_NA16: Final = 0xFFFF
_NA8: Final = 0xFF
assert RECORD_DTYPE.itemsize == RECORD_SIZE, "record dtype and struct format disagree"


class IngestResult(StrEnum):
    """What a store did with one fix (also the ``result`` label of the ingest counter)."""

    STORED = "stored"
    DUPLICATE = "duplicate"
    SUPERSEDED = "superseded"
    TOO_OLD = "too_old"
    CONFLICT = "conflict"
    JUMP = "jump"
    COURSE_FLIP = "course_flip"

    @property
    def accepted(self) -> bool:
        """True when the fix is part of the vessel's window (or already was)."""
        return self in (IngestResult.STORED, IngestResult.DUPLICATE, IngestResult.SUPERSEDED)


@dataclass(frozen=True, slots=True)
class IngestOutcome:
    """The result for one fix, with the reason when it was rejected."""

    result: IngestResult
    reason: str | None = None


def encode_fix(fix: Fix) -> bytes:
    """The packed record of a fix (the Redis sorted-set member)."""
    return struct.pack(
        RECORD_FORMAT,
        fix.t_s,
        round(fix.lat_deg * DEG_SCALE),
        round(fix.lon_deg * DEG_SCALE),
        _NA16 if fix.sog_kn is None else round(fix.sog_kn * TENTHS),
        _NA16 if fix.cog_deg is None else round(fix.cog_deg * TENTHS),
        _NA16 if fix.heading_deg is None else fix.heading_deg,
        _NA16 if fix.vessel_type is None else fix.vessel_type,
        _NA8 if fix.nav_status is None else fix.nav_status,
    )


@dataclass(frozen=True)
class Track:
    """The stored window of one vessel, oldest first (NaN where a value is not available)."""

    mmsi: int
    t_s: FloatArray
    """Epoch seconds of each fix."""
    lat_deg: FloatArray
    lon_deg: FloatArray
    sog_kn: FloatArray
    cog_deg: FloatArray
    heading_deg: FloatArray
    vessel_type: int | None
    """Ship-and-cargo type of the latest fix that reported one."""
    nav_status: int | None
    """Navigational status of the latest fix that reported one."""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @classmethod
    def from_records(cls, mmsi: int, records: npt.NDArray[np.void]) -> Track:
        """Decode packed records (sorted by time) into arrays."""
        (track,) = cls.many_from_records([mmsi], records, [len(records)])
        return track

    @classmethod
    def many_from_records(
        cls, mmsis: Sequence[int], records: npt.NDArray[np.void], counts: Sequence[int]
    ) -> list[Track]:
        """Decode the records of several vessels, concatenated in ``mmsis`` order, at once.

        ``counts[i]`` records belong to ``mmsis[i]``. Columns are decoded once for all vessels
        and each track holds views of them (one numpy pass per column, not per vessel).
        """

        def na(values: npt.NDArray[Any], missing: int, scale: float) -> FloatArray:
            out = values.astype(np.float64) / scale
            out[values == missing] = np.nan
            return out

        sizes = np.asarray(counts, np.int64)
        starts = np.cumsum(sizes) - sizes
        nonempty = sizes > 0

        def last(values: npt.NDArray[Any], missing: int) -> list[int | None]:
            """Per vessel the latest value that is not ``missing`` (None: none), in one pass."""
            out: list[int | None] = [None] * len(sizes)
            if not values.size:
                return out
            at = np.where(values != missing, np.arange(values.size), -1)
            # Non-empty vessels' starts are increasing, so each reduces exactly its records.
            which = np.flatnonzero(nonempty)
            latest = np.maximum.reduceat(at, starts[which])
            found = latest >= starts[which]
            for i, v in zip(which[found].tolist(), values[latest[found]].tolist(), strict=True):
                out[i] = int(v)
            return out

        t_s = records["t_s"].astype(np.float64)
        lat = records["lat_e7"].astype(np.float64) / DEG_SCALE
        lon = records["lon_e7"].astype(np.float64) / DEG_SCALE
        sog = na(records["sog_d"], _NA16, TENTHS)
        cog = na(records["cog_d"], _NA16, TENTHS)
        heading = na(records["heading"], _NA16, 1.0)
        vessel_types = last(records["vessel_type"], _NA16)
        nav_statuses = last(records["nav_status"], _NA8)
        out: list[Track] = []
        lo = 0
        for k, (mmsi, n) in enumerate(zip(mmsis, counts, strict=True)):
            sl = slice(lo, lo + n)
            lo += n
            out.append(
                cls(
                    mmsi=mmsi,
                    t_s=t_s[sl],
                    lat_deg=lat[sl],
                    lon_deg=lon[sl],
                    sog_kn=sog[sl],
                    cog_deg=cog[sl],
                    heading_deg=heading[sl],
                    vessel_type=vessel_types[k],
                    nav_status=nav_statuses[k],
                )
            )
        return out

    @classmethod
    def from_members(cls, mmsi: int, members: Iterable[bytes]) -> Track:
        """Decode packed records given as separate byte strings (oldest first)."""
        return cls.from_records(mmsi, np.frombuffer(b"".join(members), dtype=RECORD_DTYPE))


@runtime_checkable
class WindowStore(Protocol):
    """Where the per-vessel windows live. Every method may raise StoreUnavailableError."""

    async def ingest(self, fixes: Sequence[Fix], *, now_s: float) -> list[IngestOutcome]:
        """Apply fixes in order; one outcome per fix. ``now_s`` is the server clock (epoch s)."""
        ...

    async def window(self, mmsi: int) -> Track | None:
        """The stored window of one vessel, or None when it is unknown."""
        ...

    async def windows(self, mmsis: Sequence[int]) -> dict[int, Track]:
        """Stored windows of several vessels (one round trip); unknown ones are left out."""
        ...

    async def vessel_count(self, *, now_s: float) -> int:
        """Vessels heard within the expiry time."""
        ...

    async def ping(self) -> None:
        """Return when the store answers; raise StoreUnavailableError when it does not."""
        ...

    async def aclose(self) -> None:
        """Release connections."""
        ...


@dataclass(frozen=True)
class WindowPolicy:
    """The rules both stores apply (from the service settings)."""

    window_s: int = 36_000
    """Seconds kept behind the vessel's latest report."""
    resolution_s: int = 300
    """One fix (the latest) is kept per slot of this many seconds."""
    ttl_s: int = 86_400
    """Server-clock seconds after which a silent vessel is forgotten."""
    max_speed_kn: float = MAX_SOG_KN
    """Implied speed above which a fix is a position jump."""
    reset_after_gap_s: int = int(VOYAGE_GAP_S)
    """Neighbours further away in time are not compared (a new voyage starts afresh)."""
    max_course_change_deg: float = MAX_COURSE_CHANGE_DEG
    """A COG change above this within ``course_flip_window_s`` of a neighbour is a fix error."""
    course_flip_window_s: int = int(COURSE_FLIP_WINDOW_S)

    def __post_init__(self) -> None:
        assert self.window_s > 0, f"window_s must be positive, got {self.window_s}"
        assert 0 < self.resolution_s <= self.window_s, (
            f"resolution_s must be in 1..window_s, got {self.resolution_s}"
        )
        assert self.ttl_s > 0, f"ttl_s must be positive, got {self.ttl_s}"


def _speed_kn(t1: int, m1: bytes, t2: int, m2: bytes) -> float:
    """Implied speed (kn) between two packed fixes: geodesy.implied_speed_kn for scalars.

    Written with ``math`` (the same haversine, R = 6371.004 km) because it runs once or twice per
    ingested report; the Redis script computes the same expression.
    """
    _, la1, lo1 = struct.unpack_from("<Iii", m1)
    _, la2, lo2 = struct.unpack_from("<Iii", m2)
    p1, p2 = math.radians(la1 / DEG_SCALE), math.radians(la2 / DEG_SCALE)
    dl = math.radians(lo2 / DEG_SCALE - lo1 / DEG_SCALE)
    a = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    dist_km = 2.0 * EARTH_RADIUS_KM * math.asin(math.sqrt(min(1.0, max(0.0, a))))
    if dist_km == 0.0:
        return 0.0
    if t1 == t2:
        return math.inf
    return dist_km / (METERS_PER_NM / 1000.0) / (abs(t2 - t1) / 3600.0)


def _course_change_deg(m1: bytes, m2: bytes) -> float:
    """Absolute COG change (deg, 0-180) between two packed fixes; 0 when either has no COG."""
    (c1,) = struct.unpack_from("<H", m1, 14)
    (c2,) = struct.unpack_from("<H", m2, 14)
    if _NA16 in (c1, c2):
        return 0.0
    return float(abs((int(c2) - int(c1) + 1800) % 3600 - 1800) / TENTHS)


@dataclass
class _Vessel:
    times: list[int] = field(default_factory=list)
    members: list[bytes] = field(default_factory=list)
    seen_s: float = 0.0
    generation: int = 0
    """Set from the store's counter whenever a fix is stored (the window changed), so it is
    unique over the store's life (a forgotten vessel that returns never repeats one)."""


class InProcessWindowStore:
    """Windows in this process's memory: one process only, same behaviour as the Redis store."""

    def __init__(self, policy: WindowPolicy | None = None) -> None:
        self.policy = policy or WindowPolicy()
        self._vessels: dict[int, _Vessel] = {}
        self._lock = asyncio.Lock()
        self._next_sweep_s = 0.0
        self._generations = 0

    def _sweep(self, now_s: float) -> None:
        if now_s < self._next_sweep_s:
            return
        self._next_sweep_s = now_s + min(60.0, self.policy.ttl_s / 10)
        cutoff = now_s - self.policy.ttl_s
        for mmsi in [m for m, v in self._vessels.items() if v.seen_s <= cutoff]:
            del self._vessels[mmsi]

    def _alive(self, mmsi: int, now_s: float) -> _Vessel | None:
        vessel = self._vessels.get(mmsi)
        if vessel is not None and vessel.seen_s <= now_s - self.policy.ttl_s:
            del self._vessels[mmsi]
            return None
        return vessel

    def _apply(self, vessel: _Vessel, fix: Fix) -> IngestOutcome:
        p = self.policy
        member = encode_fix(fix)
        t = fix.t_s
        times, members = vessel.times, vessel.members
        if times and t < times[-1] - p.window_s:
            start = times[-1] - p.window_s
            # Older than the window: only useful as the fix the window's start is interpolated
            # from, i.e. when no stored fix lies between it and the start.
            k = bisect.bisect_left(times, t)
            if k < len(times) and times[k] <= start:
                return IngestOutcome(
                    IngestResult.TOO_OLD, _too_old_message(t, times[-1], window_s=p.window_s)
                )
        i = bisect.bisect_left(times, t)
        if i < len(times) and times[i] == t:
            if members[i][4:12] == member[4:12]:
                return IngestOutcome(IngestResult.DUPLICATE)
            return IngestOutcome(IngestResult.CONFLICT, _CONFLICT_MESSAGE)
        for j in (i - 1, i):
            if not 0 <= j < len(times) or abs(times[j] - t) > p.reset_after_gap_s:
                continue
            speed = _speed_kn(times[j], members[j], t, member)
            if speed > p.max_speed_kn:
                message = implied_speed_message(speed, times[j], max_speed_kn=p.max_speed_kn)
                return IngestOutcome(IngestResult.JUMP, message)
            change = _course_change_deg(members[j], member)
            if abs(times[j] - t) <= p.course_flip_window_s and change > p.max_course_change_deg:
                message = course_flip_message(
                    change, times[j], max_change_deg=p.max_course_change_deg
                )
                return IngestOutcome(IngestResult.COURSE_FLIP, message)
        slot = t // p.resolution_s
        lo = bisect.bisect_left(times, slot * p.resolution_s)
        hi = bisect.bisect_left(times, (slot + 1) * p.resolution_s)
        if any(times[k] > t for k in range(lo, hi)):
            return IngestOutcome(IngestResult.SUPERSEDED)
        del times[lo:hi], members[lo:hi]
        i = bisect.bisect_left(times, t)
        times.insert(i, t)
        members.insert(i, member)
        # Keep every fix from latest - window_s on, and the last one before (the window's start
        # is interpolated between the two).
        cut = bisect.bisect_right(times, times[-1] - p.window_s) - 1
        if cut > 0:
            del times[:cut], members[:cut]
        return IngestOutcome(IngestResult.STORED)

    async def ingest(self, fixes: Sequence[Fix], *, now_s: float) -> list[IngestOutcome]:
        """Apply fixes in order (see the module docstring for the rules)."""
        async with self._lock:
            self._sweep(now_s)
            out: list[IngestOutcome] = []
            for fix in fixes:
                vessel = self._alive(fix.mmsi, now_s)
                if vessel is None:
                    vessel = self._vessels[fix.mmsi] = _Vessel()
                vessel.seen_s = now_s
                outcome = self._apply(vessel, fix)
                if outcome.result is IngestResult.STORED:
                    self._generations += 1
                    vessel.generation = self._generations
                out.append(outcome)
            return out

    def generation(self, mmsi: int) -> int | None:
        """The vessel's window generation (changed by every stored fix), None when unknown."""
        vessel = self._alive(mmsi, time.time())
        if vessel is None or not vessel.members:
            return None
        return vessel.generation

    async def window(self, mmsi: int) -> Track | None:
        """The stored window of one vessel, or None when it is unknown or expired."""
        vessel = self._alive(mmsi, time.time())
        if vessel is None or not vessel.members:
            return None
        return Track.from_members(mmsi, vessel.members)

    async def windows(self, mmsis: Sequence[int]) -> dict[int, Track]:
        """Stored windows of several vessels; unknown ones are left out."""
        now_s = time.time()
        out: dict[int, Track] = {}
        for mmsi in dict.fromkeys(mmsis):
            vessel = self._alive(mmsi, now_s)
            if vessel is not None and vessel.members:
                out[mmsi] = Track.from_members(mmsi, vessel.members)
        return out

    async def vessel_count(self, *, now_s: float) -> int:
        """Vessels heard within the expiry time."""
        cutoff = now_s - self.policy.ttl_s
        return sum(1 for v in self._vessels.values() if v.seen_s > cutoff)

    async def ping(self) -> None:
        """Always answers."""

    async def aclose(self) -> None:
        """Nothing to release."""


_CONFLICT_MESSAGE: Final = (
    "conflicting report: a different position is already stored for this vessel at this second"
)


def _too_old_message(t_s: int, latest_s: int, *, window_s: int) -> str:
    return (
        f"report is {latest_s - t_s} s older than the vessel's latest report "
        f"(the window keeps {window_s} s)"
    )


#: Vessels per script call of the Redis store's multi-vessel scripts (the window update here, the
#: forecast cache's lookup and write-back): a batch is one pipeline of calls of up to this many
#: vessels each, one reply per call instead of one per vessel, and no call holds Redis long.
SCRIPT_VESSELS: Final = 128

#: Lua ``read_window(key)``: the window at ``key`` as one string of packed records, oldest first
#: ("" when there is none), also from a window an earlier version kept as a sorted set of the
#: same members (until the vessel's next report rewrites it); second value: whether it was one.
READ_WINDOW_LUA: Final = """
local function read_window(key)
  local w = redis.pcall('GET', key)
  if type(w) == 'table' then return table.concat(redis.call('ZRANGE', key, 0, -1)), true end
  return w or '', false
end
"""

#: The window rules of InProcessWindowStore._apply, run inside Redis for up to SCRIPT_VESSELS
#: vessels per call. KEYS: per vessel its window string and its forecast-cache hash (whose
#: field ``g``, the window generation, is incremented when a fix is stored). ARGV: window_s,
#: resolution_s, ttl_s, max_speed_kn, reset_after_gap_s, max_course_change_deg,
#: course_flip_window_s, then per vessel its fixes' packed records concatenated. Returns per
#: vessel one string of 13-byte results per fix (RESULT_DTYPE): the result code, floor(10 x
#: implied speed kn or course change deg), the neighbour's t_s. One call per up to
#: SCRIPT_VESSELS vessels, not one per vessel: the client's cost of packing a call and parsing
#: its reply (about 30 us) was most of an ingest of one report each of many vessels.
#: Like the forecast cache's scripts, a call spans hash slots (a plain Redis, not a Cluster).
#: Per vessel the script reads the window string once (``GET``), applies the fixes in order and
#: writes it back once (``SET ... EX``) when one was stored: four commands per vessel and call.
#: A call of one fix newer than the latest and in the latest's slot (a vessel reporting every
#: few seconds) overwrites the latest record in place, reading only the records it checks.
#: In a call of one or two fixes, a fix newer than the window's latest (the usual live case) is
#: applied to the string itself: the latest record is its only neighbour and its slot's records
#: are the last ones, so it checks one record, cuts the tail of its slot and the head before the
#: window, and appends. A call of more fixes, and any other fix (out of order, too old, a
#: duplicate), works on the window as Lua arrays (binary search; the same rules in the same
#: order as the in-process store), joined into the string once at the end.
WINDOW_SCRIPT: Final = (
    READ_WINDOW_LUA
    + """
local window_s = tonumber(ARGV[1])
local res = tonumber(ARGV[2])
local ttl = tonumber(ARGV[3])
local vmax = tonumber(ARGV[4])
local gap = tonumber(ARGV[5])
local maxturn = tonumber(ARGV[6])
local flip_s = tonumber(ARGV[7])
local R = 6371.004
local function pos(m)
  local t, la, lo = struct.unpack('<I4i4i4', m)
  return t, la / 1e7, lo / 1e7
end
local function speed(t1, la1, lo1, t2, la2, lo2)
  local p1, p2 = math.rad(la1), math.rad(la2)
  local dl = math.rad(lo2 - lo1)
  local a = math.sin((p2 - p1) / 2) ^ 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ^ 2
  if a > 1 then a = 1 end
  if a < 0 then a = 0 end
  local d = 2 * R * math.asin(math.sqrt(a))
  if d == 0 then return 0 end
  local dt = math.abs(t2 - t1) / 3600
  if dt == 0 then return 1e9 end
  return d / 1.852 / dt
end
local function cog(m)
  local c = struct.unpack('<I2', string.sub(m, 15, 16))
  return c
end
local function turn(m1, m2)
  local c1, c2 = cog(m1), cog(m2)
  if c1 == 65535 or c2 == 65535 then return 0 end
  return math.abs((c2 - c1 + 1800) % 3600 - 1800) / 10
end
-- Fix m (time t, position la/lo) against the stored neighbour nm: code 5 (implied speed) or
-- 6 (course flip) with its info and the neighbour's time, or 0, 0, 0.
local function neighbour(nm, m, t, la, lo)
  local t2, la2, lo2 = pos(nm)
  if math.abs(t2 - t) > gap then return 0, 0, 0 end
  local v = speed(t2, la2, lo2, t, la, lo)
  if v > vmax then return 5, math.floor(v * 10), t2 end
  local c = turn(nm, m)
  if math.abs(t2 - t) <= flip_s and c > maxturn then
    return 6, math.floor(c * 10 + 0.5), t2
  end
  return 0, 0, 0
end
-- Time of the k-th packed record (1-based) of a window string.
local function t_at(w, k)
  return (struct.unpack('<I4', w, 21 * (k - 1) + 1))
end
-- One fix m newer than the window's latest and in the latest's slot, with no fix to cut at the
-- head (a vessel reporting every few seconds: most reports), applied in place: the latest
-- record is overwritten (SETRANGE) without reading the whole window. Its result, or nil when
-- the fix is not that case (nothing was changed).
local function in_slot(key, fkey, m)
  local tail = redis.pcall('GETRANGE', key, -42, -1)
  if type(tail) ~= 'string' or #tail < 21 then return nil end
  local t, la, lo = pos(m)
  local top = string.sub(tail, -21)
  local latest = pos(top)
  local s0 = math.floor(t / res) * res
  if t <= latest or latest < s0 or (#tail == 42 and t_at(tail, 1) >= s0) then return nil end
  local code, info, nt = neighbour(top, m, t, la, lo)
  if code == 0 then
    local n = redis.call('STRLEN', key) / 21
    -- Kept: every fix from t - window_s on and the last one before, so the head is cut when
    -- the second record is at or before t - window_s.
    if n >= 3 and t_at(redis.call('GETRANGE', key, 21, 24), 1) <= t - window_s then
      return nil
    end
    redis.call('SETRANGE', key, 21 * (n - 1), m)
    redis.call('HINCRBY', fkey, 'g', 1)
  end
  redis.call('EXPIRE', key, ttl)
  redis.call('EXPIRE', fkey, ttl)
  return struct.pack('<BdI4', code, info, nt)
end
-- Apply one vessel's packed fixes to its window (key) and generation (fkey); its results.
local function apply(key, fkey, batch)
if #batch == 21 then
  local done = in_slot(key, fkey, batch)
  if done then return done end
end
local out = {}
local stored = false
-- A window an earlier version kept as a sorted set is rewritten as a string (SET replaces it).
local w, rewrite = read_window(key)
local latest = nil
if #w > 0 then latest = t_at(w, #w / 21) end
-- The window as parallel arrays T (times, ascending) and M (members), once a fix needs them.
local T, M = nil, nil
-- First index whose time is >= x (#T + 1 when none).
local function lower(x)
  local lo, hi = 1, #T + 1
  while lo < hi do
    local mid = math.floor((lo + hi) / 2)
    if T[mid] < x then lo = mid + 1 else hi = mid end
  end
  return lo
end
local function drop(first, last)
  for _ = first, last do
    table.remove(T, first)
    table.remove(M, first)
  end
end
local function to_arrays()
  T, M = {}, {}
  for k = 1, #w / 21 do
    M[k] = string.sub(w, 21 * k - 20, 21 * k)
    T[k] = t_at(w, k)
  end
end
-- More than two fixes: arrays from the start (a new string per fix would cost more).
if #batch > 21 * 2 then to_arrays() end
for off = 1, #batch, 21 do
  local m = string.sub(batch, off, off + 20)
  local t, la, lo = pos(m)
  local code, info, nt = 0, 0, 0
  if not T and (not latest or t > latest) then
    -- The usual case, a fix newer than the latest, on the string itself: no fix at its second
    -- and none after it; the latest (the last member) is its only neighbour, and its slot's
    -- members are the window's last.
    if latest then code, info, nt = neighbour(string.sub(w, -21), m, t, la, lo) end
    if code == 0 then
      local s0 = math.floor(t / res) * res
      local keep = #w / 21
      while keep > 0 and t_at(w, keep) >= s0 do keep = keep - 1 end
      -- Keep every fix from latest - window_s on, and the last one before.
      latest = t
      local j = 0
      while j < keep and t_at(w, j + 1) <= latest - window_s do j = j + 1 end
      local cut = j > 1 and j - 1 or 0
      w = string.sub(w, 21 * cut + 1, 21 * keep) .. m
      stored = true
    end
  else
    if not T then to_arrays() end
    local k = lower(t)
    if latest and t < latest - window_s and k <= #T and T[k] <= latest - window_s then
      code, nt = 3, latest
    elseif k <= #T and T[k] == t then
      if string.sub(M[k], 5, 12) == string.sub(m, 5, 12) then code = 1 else code = 4 end
    else
      local nb = {}
      if k > 1 then nb[#nb + 1] = k - 1 end
      if k <= #T then nb[#nb + 1] = k end
      for _, j in ipairs(nb) do
        if code == 0 then code, info, nt = neighbour(M[j], m, t, la, lo) end
      end
      if code == 0 then
        local s0 = math.floor(t / res) * res
        local slo, shi = lower(s0), lower(s0 + res)
        for e = slo, shi - 1 do
          if T[e] > t then code = 2 end
        end
        if code == 0 then
          drop(slo, shi - 1)
          local at = lower(t)
          table.insert(T, at, t)
          table.insert(M, at, m)
          stored = true
          if (not latest) or t > latest then latest = t end
          -- Keep every fix from latest - window_s on, and the last one before.
          local cut = lower(latest - window_s + 1) - 1
          if cut > 1 then drop(1, cut - 1) end
        end
      end
    end
  end
  out[#out + 1] = struct.pack('<BdI4', code, info, nt)
end
if T and stored then w = table.concat(M) end
if stored or rewrite then
  redis.call('SET', key, w, 'EX', ttl)
elseif latest then
  redis.call('EXPIRE', key, ttl)
end
if stored then redis.call('HINCRBY', fkey, 'g', 1) end
if latest then redis.call('EXPIRE', fkey, ttl) end
return table.concat(out)
end
local replies = {}
for i = 1, #KEYS / 2 do
  replies[i] = apply(KEYS[2 * i - 1], KEYS[2 * i], ARGV[7 + i])
end
return replies
"""
)

#: KEYS[1]: a vessel's window. Its window as one string (:data:`READ_WINDOW_LUA`).
READ_SCRIPT: Final = READ_WINDOW_LUA + "return (read_window(KEYS[1]))"

#: KEYS: windows. Returns per window the first 4 bytes (``t_s``, little-endian u32) of its
#: latest record, "" for no window: what a verifier in a process of its own needs to know of
#: each vessel that reported (``vts verify``), without reading the whole window. A window an
#: earlier release kept as a sorted set is read there.
LATEST_TIMES_SCRIPT: Final = f"""
local out = {{}}
for i = 1, #KEYS do
  local n = redis.pcall('STRLEN', KEYS[i])
  if type(n) == 'table' then
    local last = redis.call('ZRANGE', KEYS[i], -1, -1)[1]
    out[i] = last and string.sub(last, 1, 4) or ''
  elseif n >= {RECORD_SIZE} then
    out[i] = redis.call('GETRANGE', KEYS[i], n - {RECORD_SIZE}, n - {RECORD_SIZE} + 3)
  else
    out[i] = ''
  end
end
return out
"""

#: Layout of one fix's result in the window script's reply.
RESULT_DTYPE: Final = np.dtype([("code", "u1"), ("info", "<f8"), ("t_s", "<u4")])
_STORED: Final = IngestOutcome(IngestResult.STORED)

_CODES: Final = (
    IngestResult.STORED,
    IngestResult.DUPLICATE,
    IngestResult.SUPERSEDED,
    IngestResult.TOO_OLD,
    IngestResult.CONFLICT,
    IngestResult.JUMP,
    IngestResult.COURSE_FLIP,
)
#: Failures of the connection itself: the store is down, the request may be retried. A Redis
#: Cluster client raises RedisClusterException (not a RedisError) when it reaches no usable
#: cluster, e.g. ``VTS_REDIS_CLUSTER`` set for a plain Redis.
_UNAVAILABLE: Final = (RedisConnectionError, RedisTimeoutError, OSError, RedisClusterException)


class RedisWindowStore:
    """Windows in Redis, shared by every API replica (see the module docstring for the layout)."""

    def __init__(
        self,
        client: aioredis.Redis | RedisCluster,
        *,
        prefix: str = "vts",
        policy: WindowPolicy | None = None,
    ) -> None:
        """Use ``client`` (owned by the caller's lifespan); every key starts with ``prefix``. A
        ``RedisCluster`` client makes every multi-vessel script call stay in one hash slot."""
        self.client = client
        self.prefix = prefix
        self.policy = policy or WindowPolicy()
        self.cluster = isinstance(client, RedisCluster)
        self._sha: str | None = None
        self._read_sha: str | None = None
        self._latest_sha: str | None = None
        self._index_key = f"{prefix}:vessels"

    @classmethod
    def from_url(
        cls,
        url: str,
        *,
        prefix: str = "vts",
        policy: WindowPolicy | None = None,
        timeout_s: float = 2.0,
        cluster: bool = False,
    ) -> RedisWindowStore:
        """A store with its own client: hiredis parser, short timeouts, one quick retry;
        ``cluster``: ``url`` names a node of a Redis Cluster (the others are discovered)."""
        options: dict[str, Any] = {
            "socket_timeout": timeout_s,
            "socket_connect_timeout": timeout_s,
            "retry": Retry(NoBackoff(), 1),
            "retry_on_error": [RedisConnectionError, RedisTimeoutError],
            "health_check_interval": 30,
        }
        client = (
            RedisCluster.from_url(url, **options)
            if cluster
            else aioredis.Redis.from_url(url, **options)
        )
        return cls(client, prefix=prefix, policy=policy)

    def script_groups(self, mmsis: Sequence[int]) -> list[list[int]]:
        """Positions in ``mmsis`` of the vessels each multi-vessel script call takes, so that one
        pipeline of such calls covers them all: runs of up to SCRIPT_VESSELS in order on a plain
        Redis; on Redis Cluster, where the keys of one call must share a hash slot, the vessels
        of one slot (up to SCRIPT_VESSELS; one per call nearly always)."""
        n = len(mmsis)
        if not self.cluster:
            return [
                list(range(lo, min(lo + SCRIPT_VESSELS, n))) for lo in range(0, n, SCRIPT_VESSELS)
            ]
        by_slot: dict[int, list[int]] = {}
        for i, mmsi in enumerate(mmsis):
            by_slot.setdefault(key_slot(self.window_key(mmsi).encode()), []).append(i)
        return [
            group[lo : lo + SCRIPT_VESSELS]
            for group in by_slot.values()
            for lo in range(0, len(group), SCRIPT_VESSELS)
        ]

    def window_key(self, mmsi: int) -> str:
        """The key of a vessel's window, hash-tagged with its MMSI for Redis Cluster."""
        return f"{self.prefix}:{{{mmsi}}}:w"

    def forecast_key(self, mmsi: int) -> str:
        """The key of a vessel's window generation and cached forecasts (same hash slot)."""
        return f"{self.prefix}:{{{mmsi}}}:f"

    async def _load_script(self) -> str:
        sha = await self.client.script_load(WINDOW_SCRIPT)
        self._sha = str(sha)
        return self._sha

    async def _load_read_script(self) -> str:
        sha = await self.client.script_load(READ_SCRIPT)
        self._read_sha = str(sha)
        return self._read_sha

    async def _load_latest_script(self) -> str:
        sha = await self.client.script_load(LATEST_TIMES_SCRIPT)
        self._latest_sha = str(sha)
        return self._latest_sha

    async def ingest(self, fixes: Sequence[Fix], *, now_s: float) -> list[IngestOutcome]:
        """Apply fixes in order: one pipeline of script calls of up to SCRIPT_VESSELS vessels each,
        one round trip."""
        if not fixes:
            return []
        by_vessel: dict[int, list[int]] = {}
        for i, fix in enumerate(fixes):
            by_vessel.setdefault(fix.mmsi, []).append(i)
        p = self.policy
        head = (
            p.window_s,
            p.resolution_s,
            p.ttl_s,
            repr(float(p.max_speed_kn)),
            p.reset_after_gap_s,
            repr(float(p.max_course_change_deg)),
            p.course_flip_window_s,
        )
        try:
            sha = self._sha or await self._load_script()
            listed = list(by_vessel.items())
            groups = self.script_groups([mmsi for mmsi, _ in listed])
            vessels = [listed[k] for group in groups for k in group]  # in the calls' order
            calls: list[list[Any]] = []
            for group in groups:
                keys: list[Any] = []
                blobs: list[Any] = []
                for mmsi, idx in (listed[k] for k in group):
                    keys += (self.window_key(mmsi), self.forecast_key(mmsi))
                    blobs.append(b"".join([encode_fix(fixes[i]) for i in idx]))
                calls.append([len(keys), *keys, *head, *blobs])
            for attempt in range(2):
                pipe = self.client.pipeline(transaction=False)
                for call in calls:
                    pipe.evalsha(sha, *call)
                mapping: dict[str, float] = {str(m): now_s for m in by_vessel}
                pipe.zadd(self._index_key, mapping)
                replies = await pipe.execute(raise_on_error=False)
                if attempt == 0 and any(isinstance(r, NoScriptError) for r in replies):
                    sha = await self._load_script()  # Redis restarted and lost its script cache
                    continue
                break
        except _UNAVAILABLE as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        for reply in replies:
            if isinstance(reply, _UNAVAILABLE):
                raise StoreUnavailableError(f"Redis is unavailable: {reply}")
            if isinstance(reply, BaseException):
                raise StoreUnavailableError(f"Redis rejected the window update: {reply}")
        out: list[IngestOutcome] = [_STORED] * len(fixes)
        per_vessel = [r for reply in replies[: len(calls)] for r in reply]
        for (_mmsi, idx), reply in zip(vessels, per_vessel, strict=True):
            results = np.frombuffer(reply, dtype=RESULT_DTYPE)
            assert len(results) == len(idx), "window script answered for the wrong fixes"
            for k in np.flatnonzero(results["code"]).tolist():
                code, info, neighbour_t = results[k].tolist()
                out[idx[k]] = self._outcome(code, int(info), neighbour_t, fixes[idx[k]])
        return out

    def _outcome(self, code: int, speed_tenths: int, neighbour_t: int, fix: Fix) -> IngestOutcome:
        result = _CODES[code]
        if result is IngestResult.TOO_OLD:
            return IngestOutcome(
                result, _too_old_message(fix.t_s, neighbour_t, window_s=self.policy.window_s)
            )
        if result is IngestResult.CONFLICT:
            return IngestOutcome(result, _CONFLICT_MESSAGE)
        if result is IngestResult.JUMP:
            speed = math.inf if speed_tenths >= 10 * 1e8 else speed_tenths / TENTHS
            message = implied_speed_message(
                speed, neighbour_t, max_speed_kn=self.policy.max_speed_kn
            )
            return IngestOutcome(result, message)
        if result is IngestResult.COURSE_FLIP:
            message = course_flip_message(
                speed_tenths / TENTHS, neighbour_t, max_change_deg=self.policy.max_course_change_deg
            )
            return IngestOutcome(result, message)
        return IngestOutcome(result)

    async def window(self, mmsi: int) -> Track | None:
        """The stored window of one vessel, or None when it is unknown or expired."""
        return (await self.windows([mmsi])).get(mmsi)

    async def windows(self, mmsis: Sequence[int]) -> dict[int, Track]:
        """Stored windows of several vessels in one pipeline; unknown ones are left out.

        Each window comes back as one string (its members concatenated by a script), so the
        client parses one reply per vessel instead of one per fix.
        """
        wanted = list(dict.fromkeys(mmsis))
        if not wanted:
            return {}
        try:
            sha = self._read_sha or await self._load_read_script()
            for attempt in range(2):
                pipe = self.client.pipeline(transaction=False)
                for mmsi in wanted:
                    pipe.evalsha(sha, 1, self.window_key(mmsi))
                replies = await pipe.execute(raise_on_error=False)
                if attempt == 0 and any(isinstance(r, NoScriptError) for r in replies):
                    sha = await self._load_read_script()
                    continue
                break
        except _UNAVAILABLE as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        except RedisError as exc:
            raise StoreUnavailableError(f"Redis failed to read windows: {exc}") from exc
        for blob in replies:
            if isinstance(blob, BaseException):
                raise StoreUnavailableError(f"Redis failed to read windows: {blob}")
        known = [(m, b) for m, b in zip(wanted, replies, strict=True) if b]
        records = np.frombuffer(b"".join(b for _, b in known), dtype=RECORD_DTYPE)
        tracks = Track.many_from_records(
            [m for m, _ in known], records, [len(b) // RECORD_SIZE for _, b in known]
        )
        return {t.mmsi: t for t in tracks}

    async def heard_since(self, since_s: float) -> dict[int, float]:
        """``{mmsi: server time}`` of the vessels whose reports an ingest took after
        ``since_s`` (epoch s, exclusive), from the vessel index every replica writes."""
        low = "-inf" if since_s == -math.inf else f"({since_s!r}"
        try:
            rows: list[Any] = await self.client.zrangebyscore(
                self._index_key, low, "+inf", withscores=True
            )
        except (*_UNAVAILABLE, RedisError) as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        return {int(row[0]): float(row[1]) for row in rows}

    async def latest_fix_times(self, mmsis: Sequence[int]) -> dict[int, float]:
        """``{mmsi: t_s}`` of each known vessel's latest stored fix (one round trip; unknown
        vessels are left out), reading 4 bytes of each window rather than the window."""
        wanted = list(dict.fromkeys(mmsis))
        if not wanted:
            return {}
        chunks = [[wanted[k] for k in group] for group in self.script_groups(wanted)]
        try:
            sha = self._latest_sha or await self._load_latest_script()
            for attempt in range(2):
                pipe = self.client.pipeline(transaction=False)
                for chunk in chunks:
                    pipe.evalsha(sha, len(chunk), *(self.window_key(m) for m in chunk))
                replies = await pipe.execute(raise_on_error=False)
                if attempt == 0 and any(isinstance(r, NoScriptError) for r in replies):
                    sha = await self._load_latest_script()
                    continue
                break
        except (*_UNAVAILABLE, RedisError) as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        for reply in replies:
            if isinstance(reply, BaseException):
                raise StoreUnavailableError(f"Redis failed to read the latest fixes: {reply}")
        out: dict[int, float] = {}
        for chunk, reply in zip(chunks, replies, strict=True):
            for mmsi, head in zip(chunk, reply, strict=True):
                if len(head) == 4:
                    out[mmsi] = float(struct.unpack("<I", head)[0])
        return out

    async def vessel_count(self, *, now_s: float) -> int:
        """Vessels heard within the expiry time (the index is pruned as a side effect)."""
        try:
            pipe = self.client.pipeline(transaction=False)
            pipe.zremrangebyscore(self._index_key, "-inf", now_s - self.policy.ttl_s)
            pipe.zcard(self._index_key)
            _, count = await pipe.execute()
        except (*_UNAVAILABLE, RedisError) as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        return int(count)

    async def ping(self) -> None:
        """Raise StoreUnavailableError unless Redis answers PING."""
        try:
            await self.client.ping()
        except (*_UNAVAILABLE, RedisError) as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc

    async def aclose(self) -> None:
        """Close the client's connection pool."""
        await self.client.aclose()
