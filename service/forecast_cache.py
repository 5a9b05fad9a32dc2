"""Forecasts cached per (vessel, window generation, horizon, model version), shared by replicas.

A forecast is a function of the vessel's stored window and the model, so it is computed once per
window and served again until the window changes. The window store keeps a **generation** per
vessel that changes, in the same atomic step, whenever a fix is stored
(:mod:`service.window_store`); a cached forecast carries the generation it was computed from and
is served only while that generation is current. So an answer given after a report was accepted
always starts from that report: never stale, whichever replica ingested it.

The model part of the key is its version and a digest of its sidecar (a recalibrated
``radius90_km`` table with the same ONNX file is a new key). Where the forecasts live follows
the store:

- Redis (:class:`RedisCacheBackend`): in the vessel's hash ``{prefix}:{<mmsi>}:f`` beside its
  window (field ``g`` the generation, field ``h<horizon>`` the forecast as
  ``<generation>\\n<model version>\\n<method>\\n<JSON>``), shared by every replica and worker and
  expiring with the window. One registered script answers a lookup in one round trip: the cached
  JSON when generation and model match, else the window to compute from (with the generation it
  was read at). A computed forecast is written back by a second script only if the generation is
  still the one it was computed from, so a forecast racing an ingest is never cached. The
  answer does not wait for that write (:meth:`ForecastCache._write_back`): until it lands, this
  process serves the computed forecast to a request for the same window itself. A batch
  is one pipeline of script calls of up to SCRIPT_VESSELS vessels each (one reply per call, not
  per vessel); on Redis Cluster each call takes the vessels of one hash slot
  (:meth:`service.window_store.RedisWindowStore.script_groups`).
- In-process (:class:`InProcessCacheBackend`): a bounded dict checked against the in-process
  store's generation (one process only, like that store).
- Any other store (tests' stand-ins): :class:`PassThroughBackend`, nothing cached.

The whole serialised forecast is cached (:func:`bodies_of`: ``forecast_body``'s objects, then
orjson), so a cached answer carries exactly the fields of a computed one. Hits and misses are
counted in ``vts_forecast_cache_hits_total`` / ``vts_forecast_cache_misses_total``. Only computed
forecasts go to the forecast sink (the forecast log), once per window and horizon; answering
again from the cache issues nothing new.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np
import orjson
from redis.exceptions import NoScriptError, RedisClusterException, RedisError

from service.core.ais import STEP_S
from service.core.geodesy import FloatArray
from service.errors import StoreUnavailableError
from service.forecasting import ForecastArrays, Method, ServingPolicy, forecast_arrays
from service.metrics import Metrics
from service.report_validation import format_timestamp
from service.window_store import (
    READ_WINDOW_LUA,
    RECORD_DTYPE,
    RECORD_SIZE,
    InProcessWindowStore,
    RedisWindowStore,
    Track,
    WindowStore,
)

log = logging.getLogger("vts.forecast_cache")

#: Model key of forecasts served without a model (fallbacks only).
NO_MODEL: Final = "no-model"
#: Misses above this many vessels are computed on a worker thread (the event loop keeps serving).
THREAD_MIN_VESSELS: Final = 32


#: KEYS: (window, forecast hash) of each vessel. ARGV[1] model version, then one field
#: (h<horizon>) per vessel. Returns three items per vessel: 1, "<method>\n<json>", "" on a hit,
#: else 0, the generation, the window's packed members ("" when there is no window; read as
#: :data:`service.window_store.READ_SCRIPT` reads it).
LOOKUP_SCRIPT: Final = (
    READ_WINDOW_LUA
    + """
local out = {}
for i = 1, #KEYS / 2 do
  local w, f = KEYS[2 * i - 1], KEYS[2 * i]
  local v = redis.call('HMGET', f, 'g', ARGV[i + 1])
  local g = v[1] or '0'
  local hit = false
  if v[2] then
    local pre = g .. '\\n' .. ARGV[1] .. '\\n'
    if string.sub(v[2], 1, #pre) == pre and redis.call('EXISTS', w) == 1 then
      out[#out + 1] = 1
      out[#out + 1] = string.sub(v[2], #pre + 1)
      out[#out + 1] = ''
      hit = true
    end
  end
  if not hit then
    out[#out + 1] = 0
    out[#out + 1] = g
    out[#out + 1] = read_window(w)
  end
end
return out
"""
)

#: KEYS: (window, forecast hash) of each vessel. ARGV: per vessel its field and the value to
#: store, "<generation computed from>\n<model>\n<method>\n<json>" (two arguments, not three:
#: the client's cost of packing a call is per argument). Each is stored only while its
#: generation is current and its window exists; the hash then expires with the window. Returns
#: how many were stored.
STORE_SCRIPT: Final = """
local stored = 0
for i = 1, #KEYS / 2 do
  local w, f = KEYS[2 * i - 1], KEYS[2 * i]
  local field, value = ARGV[2 * i - 1], ARGV[2 * i]
  local gen = string.sub(value, 1, string.find(value, '\\n', 1, true) - 1)
  if (redis.call('HGET', f, 'g') or '0') == gen then
    local ttl = redis.call('PTTL', w)
    if ttl > 0 then
      redis.call('HSET', f, field, value)
      redis.call('PEXPIRE', f, ttl)
      stored = stored + 1
    end
  end
end
return stored
"""


@dataclass(frozen=True, slots=True)
class Served:
    """One answered forecast: its method and its JSON body (a ForecastOut object)."""

    method: str
    body: bytes


@dataclass(frozen=True, slots=True)
class Lookup:
    """What the cache holds for one (vessel, horizon): a hit, or the window to compute from."""

    hit: Served | None = None
    track: Track | None = None
    generation: int | None = None
    """The window generation ``track`` was read at; None: do not cache what is computed."""


@dataclass(frozen=True, slots=True)
class Entry:
    """A computed forecast to cache."""

    mmsi: int
    horizon_h: int
    generation: int
    served: Served


class CacheBackend(Protocol):
    """Where cached forecasts live (see the module docstring)."""

    async def lookup(self, wanted: Sequence[tuple[int, int]], model: str) -> list[Lookup | None]:
        """One entry per ``(mmsi, horizon_h)``; None for an unknown vessel. One round trip."""
        ...

    async def put(self, entries: Sequence[Entry], model: str) -> int:
        """Cache what is still current; how many were stored. One round trip."""
        ...


def _field(horizon_h: int) -> str:
    return f"h{horizon_h}"


def _split(value: bytes) -> Served:
    method, _, body = value.partition(b"\n")
    return Served(method.decode(), body)


class RedisCacheBackend:
    """Forecasts in the vessel's Redis hash beside its window, shared by all replicas."""

    def __init__(self, store: RedisWindowStore) -> None:
        self.store = store
        self._shas: dict[str, str] = {}

    async def _run(self, script: str, calls: Sequence[tuple[list[str], list[Any]]]) -> list[Any]:
        client = self.store.client
        try:
            sha = self._shas.get(script) or str(await client.script_load(script))
            self._shas[script] = sha
            for attempt in range(2):
                pipe = client.pipeline(transaction=False)
                for keys, args in calls:
                    pipe.evalsha(sha, len(keys), *keys, *args)
                replies = await pipe.execute(raise_on_error=False)
                if attempt == 0 and any(isinstance(r, NoScriptError) for r in replies):
                    sha = self._shas[script] = str(await client.script_load(script))
                    continue
                break
        except (OSError, RedisError, RedisClusterException) as exc:
            raise StoreUnavailableError(f"Redis is unavailable: {exc}") from exc
        for reply in replies:
            if isinstance(reply, BaseException):
                raise StoreUnavailableError(f"Redis failed the forecast cache: {reply}")
        return list(replies)

    def _keys(self, mmsis: Sequence[int]) -> list[str]:
        keys: list[str] = []
        for m in mmsis:
            keys += (self.store.window_key(m), self.store.forecast_key(m))
        return keys

    async def lookup(self, wanted: Sequence[tuple[int, int]], model: str) -> list[Lookup | None]:
        """Hits, or windows with their generation, of every ``(mmsi, horizon_h)``."""
        if not wanted:
            return []
        groups = self.store.script_groups([m for m, _ in wanted])
        chunks = [[wanted[k] for k in group] for group in groups]
        replies = await self._run(
            LOOKUP_SCRIPT,
            [
                (self._keys([m for m, _ in chunk]), [model, *(_field(h) for _, h in chunk)])
                for chunk in chunks
            ],
        )
        flat = [x for reply in replies for x in reply]
        order = [k for group in groups for k in group]  # position in ``wanted`` of each reply
        out: list[Lookup | None] = [None] * len(wanted)
        misses: list[tuple[int, int, bytes, int]] = []
        for j, k in enumerate(order):
            code, a, b = flat[3 * j : 3 * j + 3]
            if int(code) == 1:
                out[k] = Lookup(hit=_split(a))
            elif b:
                misses.append((k, wanted[k][0], b, int(a)))
        if misses:
            blobs = [b for _, _, b, _ in misses]
            records = np.frombuffer(b"".join(blobs), dtype=RECORD_DTYPE)
            tracks = Track.many_from_records(
                [m for _, m, _, _ in misses], records, [len(b) // RECORD_SIZE for b in blobs]
            )
            for (k, _m, _b, g), track in zip(misses, tracks, strict=True):
                out[k] = Lookup(track=track, generation=g)
        return out

    async def put(self, entries: Sequence[Entry], model: str) -> int:
        """Write the entries whose generation is still current (one pipeline)."""
        if not entries:
            return 0
        calls = []
        model_b = model.encode()
        for group in self.store.script_groups([e.mmsi for e in entries]):
            chunk = [entries[k] for k in group]
            args: list[Any] = []
            for e in chunk:
                value = b"%d\n%s\n%s\n%s" % (
                    e.generation,
                    model_b,
                    e.served.method.encode(),
                    e.served.body,
                )
                args += (_field(e.horizon_h), value)
            calls.append((self._keys([e.mmsi for e in chunk]), args))
        replies = await self._run(STORE_SCRIPT, calls)
        return sum(int(r) for r in replies)


class InProcessCacheBackend:
    """Forecasts in this process, checked against the in-process store's generations."""

    def __init__(self, store: InProcessWindowStore, *, max_entries: int = 100_000) -> None:
        self.store = store
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple[int, int], tuple[int, str, Served]] = OrderedDict()

    async def lookup(self, wanted: Sequence[tuple[int, int]], model: str) -> list[Lookup | None]:
        """Hits from the dict; misses read from the store with the generation before the read."""
        out: list[Lookup | None] = []
        misses: dict[int, int | None] = {}
        for mmsi, h in wanted:
            generation = self.store.generation(mmsi)
            entry = self._entries.get((mmsi, h))
            if generation is not None and entry is not None and entry[:2] == (generation, model):
                out.append(Lookup(hit=entry[2]))
            else:
                out.append(None)
                misses[mmsi] = generation
        if misses:
            windows = await self.store.windows(list(misses))
            for k, (mmsi, _h) in enumerate(wanted):
                if out[k] is None and mmsi in windows:
                    out[k] = Lookup(track=windows[mmsi], generation=misses[mmsi])
        return out

    async def put(self, entries: Sequence[Entry], model: str) -> int:
        """Keep the entries whose generation is still current (oldest dropped over the bound)."""
        stored = 0
        for e in entries:
            if self.store.generation(e.mmsi) != e.generation:
                continue
            key = (e.mmsi, e.horizon_h)
            self._entries[key] = (e.generation, model, e.served)
            self._entries.move_to_end(key)
            stored += 1
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return stored


class PassThroughBackend:
    """No cache: every lookup reads the window (stores without generations)."""

    def __init__(self, store: WindowStore) -> None:
        self.store = store

    async def lookup(self, wanted: Sequence[tuple[int, int]], model: str) -> list[Lookup | None]:
        """The windows; nothing is ever a hit."""
        windows = await self.store.windows(list(dict.fromkeys(m for m, _ in wanted)))
        return [Lookup(track=windows[m]) if m in windows else None for m, _ in wanted]

    async def put(self, entries: Sequence[Entry], model: str) -> int:
        """Nothing is kept."""
        return 0


def backend_for(store: WindowStore) -> CacheBackend:
    """The cache that goes with a store (see the module docstring)."""
    if isinstance(store, RedisWindowStore):
        return RedisCacheBackend(store)
    if isinstance(store, InProcessWindowStore):
        return InProcessCacheBackend(store)
    return PassThroughBackend(store)


class Sink(Protocol):
    """Receives computed forecasts (``service.resources.ForecastSink``)."""

    def submit(self, forecasts: Sequence[Any]) -> None:
        """Take forecast objects (dicts); must neither block nor raise."""
        ...


@dataclass
class ForecastCache:
    """Cached forecasts over a backend; computes the misses in one batched rollout per horizon."""

    backend: CacheBackend
    metrics: Metrics | None = None
    radius_multiplier: Callable[[], FloatArray | None] | None = None
    """The live recalibration's per-horizon factor of ``radius90_km`` for forecasts computed
    now (:meth:`service.recalibration.LiveRecalibration.multiplier`); None: as calibrated."""
    _model_keys: dict[int, tuple[object, str]] = field(default_factory=dict)
    _in_flight: dict[tuple[int, int, int, str], Served] = field(default_factory=dict)
    """Computed forecasts whose write-back has not landed yet, by (mmsi, horizon, generation,
    model key): this process serves them to a request for the same window meanwhile."""
    _writes: set[asyncio.Task[None]] = field(default_factory=set)

    def model_key(self, policy: ServingPolicy | None) -> str:
        """The model part of the cache key: its version and a digest of its sidecar, so that a
        recalibrated sidecar (new ``radius90_km`` table, same ONNX and version) is a new key."""
        if policy is None:
            return NO_MODEL
        known = self._model_keys.get(id(policy))
        if known is not None and known[0] is policy:
            return known[1]
        card = getattr(policy, "card", None)
        digest = hashlib.sha256(repr(card).encode()).hexdigest()[:12] if card is not None else ""
        key = f"{policy.version}:{digest}" if digest else policy.version
        self._model_keys[id(policy)] = (policy, key)
        return key

    async def forecasts(
        self,
        wanted: Sequence[tuple[int, int]],
        *,
        policy: ServingPolicy | None,
        sink: Sink | None = None,
        observe_inference_s: Callable[[float], None] | None = None,
        in_thread: bool = False,
    ) -> list[Served | None]:
        """The forecast of every ``(mmsi, horizon_h)`` in order; None for an unknown vessel.

        One lookup round trip; the misses of each horizon are rolled out together (on a worker
        thread when ``in_thread`` and there are more than THREAD_MIN_VESSELS); their write-back
        is one round trip started once they are computed, which the answer does not wait for
        (:meth:`_write_back`). Computed forecasts go to ``sink``. Store errors are raised.
        """
        keys = list(dict.fromkeys(wanted))
        model = self.model_key(policy)
        found = await self.backend.lookup(keys, model)
        answers: dict[tuple[int, int], Served | None] = {}
        todo: dict[int, list[tuple[int, Lookup]]] = {}
        for key, lookup in zip(keys, found, strict=True):
            if lookup is None or lookup.hit is not None:
                answers[key] = None if lookup is None else lookup.hit
                continue
            pending = None
            if lookup.generation is not None and self._in_flight:
                pending = self._in_flight.get((*key, lookup.generation, model))
            if pending is not None:
                answers[key] = pending
            else:
                todo.setdefault(key[1], []).append((key[0], lookup))
        hits = sum(1 for a in answers.values() if a is not None)
        entries: list[Entry] = []
        computed: list[dict[str, Any]] = []
        for horizon_h, items in todo.items():
            tracks = [lookup.track for _, lookup in items if lookup.track is not None]
            scale = self.radius_multiplier() if self.radius_multiplier is not None else None
            if in_thread and len(tracks) > THREAD_MIN_VESSELS:
                bodies = await asyncio.to_thread(
                    _compute, tracks, policy, horizon_h, observe_inference_s, scale
                )
            else:
                bodies = _compute(tracks, policy, horizon_h, observe_inference_s, scale)
            for (mmsi, lookup), (out, served) in zip(items, bodies, strict=True):
                answers[(mmsi, horizon_h)] = served
                computed.append(out)
                if lookup.generation is not None:
                    entries.append(Entry(mmsi, horizon_h, lookup.generation, served))
        if entries:
            self._write_back(entries, model)
        if self.metrics is not None:
            m = self.metrics
            m.forecast_cache_hits.inc(hits)
            m.forecast_cache_misses.inc(len(computed))
            by_method: dict[str, int] = {}
            for a in answers.values():
                if a is not None:
                    by_method[a.method] = by_method.get(a.method, 0) + 1
            for method, n in by_method.items():
                m.forecasts.labels(method).inc(n)
        if computed and sink is not None:
            sink.submit(computed)
        return [answers[key] for key in wanted]

    def _write_back(self, entries: list[Entry], model: str) -> None:
        """Cache ``entries`` on a task of the event loop, so the answers go out without waiting
        for the store's reply (a 1,000-vessel batch's write-back is ~15-20 ms; every single
        forecast's one more round trip). Until the write lands they are in :attr:`_in_flight`:
        this process asking again for the same window gets them, not a second rollout, and
        they stay correct, being keyed by the generation they were computed from (the store
        refuses the write itself if a report arrived meanwhile). Another replica asking in
        that gap recomputes, as it would have had it asked a moment earlier."""
        keys = [(e.mmsi, e.horizon_h, e.generation, model) for e in entries]
        for key, e in zip(keys, entries, strict=True):
            self._in_flight[key] = e.served
        task = asyncio.get_running_loop().create_task(self._put(entries, model, keys))
        self._writes.add(task)
        task.add_done_callback(self._writes.discard)

    async def _put(
        self, entries: list[Entry], model: str, keys: list[tuple[int, int, int, str]]
    ) -> None:
        try:
            # The answers were right either way; a failed write-back only costs a recomputation.
            await self.backend.put(entries, model)
        except StoreUnavailableError:
            pass
        except Exception:  # a task's error would otherwise go unseen until it is collected
            log.exception("forecast cache write-back failed")
        finally:
            for key, e in zip(keys, entries, strict=True):
                if self._in_flight.get(key) is e.served:
                    del self._in_flight[key]

    async def drain(self) -> None:
        """Wait for every write-back started so far (shutdown, before the store closes)."""
        while self._writes:
            await asyncio.gather(*self._writes, return_exceptions=True)


def _compute(
    tracks: list[Track],
    policy: ServingPolicy | None,
    horizon_h: int,
    observe_inference_s: Callable[[float], None] | None,
    radius_multiplier: FloatArray | None = None,
) -> list[tuple[dict[str, Any], Served]]:
    arrays = forecast_arrays(
        tracks=tracks,
        policy=policy,
        horizon_h=horizon_h,
        observe_inference_s=observe_inference_s,
        radius_multiplier=radius_multiplier,
    )
    out = []
    factors = None if radius_multiplier is None else radius_multiplier[:horizon_h].tolist()
    for body in bodies_of(arrays):
        served = Served(body["method"], orjson.dumps(body))
        if factors is not None:
            # For the forecast log only (after the answer is serialised): what the verifier
            # divides out to score the sidecar's own radius (service.recalibration).
            body["radius_multiplier"] = factors
        out.append((body, served))
    return out


#: From this many distinct times on, whole-second timestamps are formatted in one numpy call.
_VECTOR_TIMES: Final = 64
#: Whole seconds in [0, this) format the same through numpy as through time.strftime (years
#: 1970-9999, four digits).
_YEAR_10000_S: Final = 253_402_300_800


def _timestamps(times: set[float]) -> dict[float, str]:
    """:func:`service.report_validation.format_timestamp` of each time; many whole-second times
    in one ``np.datetime_as_string`` call (the same text) instead of one strftime each."""
    out: dict[float, str] = {}
    if len(times) >= _VECTOR_TIMES:
        t = np.fromiter(times, np.float64, len(times))
        whole = t[(t == np.floor(t)) & (t >= 0) & (t < _YEAR_10000_S)]
        text = np.datetime_as_string(whole.astype(np.int64).astype("datetime64[s]"), unit="s")
        out = {v: s + "Z" for v, s in zip(whole.tolist(), text.tolist(), strict=True)}
    for v in times:
        if v not in out:
            out[v] = format_timestamp(v)
    return out


def bodies_of(arrays: ForecastArrays) -> list[dict[str, Any]]:
    """:func:`service.api.schemas.forecast_body` of each forecast of ``arrays`` (the same
    objects, key for key and in the same order; a test pins that), straight from the arrays,
    with the batch's timestamps formatted together (:func:`_timestamps`)."""
    tracks = arrays.tracks
    t0 = [float(tr.t_s[-1]) for tr in tracks]
    ahead = [(k + 1, (k + 1) * STEP_S) for k in range(arrays.horizon_h)]
    times = set(t0)
    times.update(t + dt for t in t0 for _, dt in ahead)
    stamp = _timestamps(times)
    lat_l, lon_l = arrays.lat_deg.tolist(), arrays.lon_deg.tolist()
    radius_l = arrays.radius90_km.tolist()
    out = []
    for i, tr in enumerate(tracks):
        method = arrays.methods[i]
        lat_i, lon_i, radius_i = lat_l[i], lon_l[i], radius_l[i]
        t = t0[i]
        out.append(
            {
                "mmsi": tr.mmsi,
                "method": method.value,
                "model_version": arrays.version if method is Method.CNN_PPO else None,
                "origin": {
                    "timestamp": stamp[t],
                    "lat": float(tr.lat_deg[-1]),
                    "lon": float(tr.lon_deg[-1]),
                },
                "points": [
                    {
                        "horizon_h": h,
                        "timestamp": stamp[t + dt],
                        "lat": lat_i[k],
                        "lon": lon_i[k],
                        "radius90_km": radius_i[k],
                    }
                    for k, (h, dt) in enumerate(ahead)
                ],
                "history_h": arrays.history_h[i],
            }
        )
    return out


def batch_body(served: Sequence[Served], missing: Sequence[int]) -> bytes:
    """The JSON of a ForecastBatch from the forecasts' bodies, without re-encoding them."""
    return b'{"forecasts":[%s],"missing":%s}' % (
        b",".join(s.body for s in served),
        orjson.dumps(list(missing)),
    )
