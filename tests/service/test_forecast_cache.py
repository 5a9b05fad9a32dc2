"""The forecast cache: hits, misses, invalidation by ingest, never stale (both stores, replicas)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import orjson
import pytest
from fastapi.testclient import TestClient

from service.forecast_cache import Entry, ForecastCache, backend_for
from service.predictor import OnnxPolicy
from service.report_validation import Fix, format_timestamp
from service.window_store import InProcessWindowStore, WindowPolicy, WindowStore
from tests.service.stores import REDIS_URL, delete_prefix, redis_store, test_prefix
from tests.service.test_api_forecasts import MMSI, T0, ingest, reports


def metric(client: TestClient, name: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} not exported")


def later_report(minutes: int, **fields: Any) -> dict[str, Any]:
    """The next report of the vessel of ``reports(MMSI, ...)``, ``minutes`` after T0."""
    return reports(MMSI, minutes, every_min=minutes, **fields)[-1]


def test_asking_again_is_a_hit_and_a_new_report_is_served_at_once(
    make_client: Callable[..., TestClient], store_kind: dict[str, Any]
) -> None:
    client = make_client(**store_kind)
    ingest(client, reports(MMSI, 11 * 60, every_min=6))
    first = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert first["method"] == "cnn-ppo"
    again = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert again == first
    assert metric(client, "vts_forecast_cache_hits_total") == 1.0
    assert metric(client, "vts_forecast_cache_misses_total") == 1.0
    assert metric(client, "vts_inference_duration_seconds_count") == 4.0  # one rollout only
    # Another horizon is another entry; the batch endpoint reuses the cached 4 h forecast.
    two = client.get(f"/v1/vessels/{MMSI}/forecast", params={"horizon_h": 2}).json()
    assert two["points"] == first["points"][:2]
    batch = client.post("/v1/forecasts", json={"mmsis": [MMSI], "horizon_h": 4}).json()
    assert batch["forecasts"] == [first]
    assert metric(client, "vts_forecast_cache_hits_total") == 2.0
    # A new report invalidates: the next answer starts from it.
    new = later_report(11 * 60 + 3)
    assert client.post("/v1/positions", json=new).json()["result"] == "stored"
    after = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert after["origin"]["timestamp"] == new["timestamp"]
    assert after != first
    # A duplicate changes nothing: still cached.
    hits = metric(client, "vts_forecast_cache_hits_total")
    assert client.post("/v1/positions", json=new).json()["result"] == "duplicate"
    assert client.get(f"/v1/vessels/{MMSI}/forecast").json() == after
    assert metric(client, "vts_forecast_cache_hits_total") == hits + 1
    # A late report inside the window (not the newest) changes the window: recomputed.
    late = later_report(11 * 60 - 3)  # an empty 300 s slot between two stored fixes
    late["lat"] -= 0.002
    assert client.post("/v1/positions", json=late).json()["result"] == "stored"
    misses = metric(client, "vts_forecast_cache_misses_total")
    redone = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert metric(client, "vts_forecast_cache_misses_total") == misses + 1
    assert redone["origin"]["timestamp"] == new["timestamp"]
    assert str(MMSI) not in client.get("/metrics").text  # no MMSI label


def test_two_replicas_on_one_redis_never_serve_a_stale_forecast(
    make_client: Callable[..., TestClient],
) -> None:
    prefix = test_prefix()
    try:
        a = make_client(redis_url=REDIS_URL, redis_key_prefix=prefix)
        b = make_client(redis_url=REDIS_URL, redis_key_prefix=prefix)
        ingest(a, reports(MMSI, 11 * 60, every_min=6))
        first = a.get(f"/v1/vessels/{MMSI}/forecast").json()
        # Replica b finds a's forecast in Redis: no rollout of its own.
        assert b.get(f"/v1/vessels/{MMSI}/forecast").json() == first
        assert metric(b, "vts_forecast_cache_hits_total") == 1.0
        assert metric(b, "vts_inference_duration_seconds_count") == 0.0
        for k in range(1, 6):  # b ingests, a answers, and the other way round
            ingester, asker = (b, a) if k % 2 else (a, b)
            new = later_report(11 * 60 + 2 * k)
            r = ingester.post("/v1/positions/batch", json={"reports": [new]})
            assert r.json()["accepted"] == 1
            got = asker.get(f"/v1/vessels/{MMSI}/forecast").json()
            assert got["origin"]["timestamp"] == new["timestamp"]
            batch = ingester.post("/v1/forecasts", json={"mmsis": [MMSI]}).json()
            assert batch["forecasts"] == [got]  # the other replica's answer, from the cache
    finally:
        asyncio.run(delete_prefix(REDIS_URL, prefix))


async def _stores(kind: str) -> AsyncIterator[WindowStore]:
    if kind == "in-process":
        yield InProcessWindowStore(WindowPolicy())
        return
    async for store in redis_store(WindowPolicy()):
        yield store


def _fix(minute: int) -> Fix:
    return Fix(
        mmsi=MMSI,
        t_s=T0 + 60 * minute,
        lat_deg=round(40.0 + 0.0022 * minute, 7),
        lon_deg=round(-73.0 + 0.0015 * minute, 7),
    )


@pytest.mark.anyio
@pytest.mark.parametrize("kind", ["in-process", "redis"])
async def test_a_forecast_computed_while_a_report_arrives_is_not_cached(
    kind: str, actor_path: Path
) -> None:
    policy = OnnxPolicy(actor_path)
    async for store in _stores(kind):
        cache = ForecastCache(backend_for(store))
        model = cache.model_key(policy)
        assert model.startswith(policy.version + ":")
        await store.ingest([_fix(m) for m in range(0, 11 * 60, 6)], now_s=time.time())
        backend = cache.backend
        (lookup,) = await backend.lookup([(MMSI, 4)], model)
        assert lookup is not None and lookup.hit is None and lookup.track is not None
        # A report is accepted between the read and the write-back of the forecast ...
        (outcome,) = await store.ingest([_fix(11 * 60)], now_s=time.time())
        assert outcome.result.value == "stored"
        (served,) = await cache.forecasts([(MMSI, 4)], policy=policy)
        assert served is not None
        await cache.drain()  # the write-back does not hold up the answer
        # ... so the forecast from the older window is refused by the cache.
        assert lookup.generation is not None
        stale = Entry(MMSI, 4, lookup.generation, served)
        assert await backend.put([stale], model) == 0
        (hit,) = await backend.lookup([(MMSI, 4)], model)
        assert hit is not None and hit.hit is not None
        origin = orjson.loads(hit.hit.body)["origin"]["timestamp"]
        assert origin == format_timestamp(T0 + 60 * 11 * 60)
        # Another model version never gets this model's forecast.
        (other,) = await backend.lookup([(MMSI, 4)], "another-model")
        assert other is not None and other.hit is None
        # An unknown vessel is None, not a miss.
        assert await backend.lookup([(MMSI + 1, 4)], model) == [None]


def test_a_large_batch_reuses_what_is_cached_and_recomputes_only_what_changed(
    make_client: Callable[..., TestClient], store_kind: dict[str, Any]
) -> None:
    client = make_client(**store_kind)
    vessels = [MMSI + k for k in range(300)]  # more than one script call's worth
    batch = [r for m in vessels for r in reports(m, 70, every_min=10)]
    assert client.post("/v1/positions/batch", json={"reports": batch}).json()["accepted"] == len(
        batch
    )
    body = {"mmsis": [*vessels[:150], 999_999_999, *vessels[150:]], "horizon_h": 3}
    cold = client.post("/v1/forecasts", json=body).json()
    assert cold["missing"] == [999_999_999] and len(cold["forecasts"]) == 300
    assert [f["mmsi"] for f in cold["forecasts"]] == vessels
    assert metric(client, "vts_forecast_cache_misses_total") == 300.0
    warm = client.post("/v1/forecasts", json=body).json()
    assert warm == cold
    assert metric(client, "vts_forecast_cache_hits_total") == 300.0
    moved = reports(vessels[170], 80, every_min=80)[-1]
    assert client.post("/v1/positions", json=moved).json()["result"] == "stored"
    again = client.post("/v1/forecasts", json=body).json()
    assert metric(client, "vts_forecast_cache_misses_total") == 301.0
    pairs = zip(cold["forecasts"], again["forecasts"], strict=True)
    changed = [k for k, (a, b) in enumerate(pairs) if a != b]
    assert changed == [170]
    assert again["forecasts"][170]["origin"]["timestamp"] == moved["timestamp"]


def test_a_recalibrated_sidecar_is_a_new_model_key() -> None:
    from types import SimpleNamespace

    from service.forecast_cache import NO_MODEL, PassThroughBackend

    cache = ForecastCache(PassThroughBackend(InProcessWindowStore()))
    old = SimpleNamespace(version="v1", card={"calibration": [1.0, 2.0]})
    new = SimpleNamespace(version="v1", card={"calibration": [1.0, 2.5]})
    keys = {cache.model_key(old), cache.model_key(new)}  # type: ignore[arg-type]
    assert len(keys) == 2 and all(k.startswith("v1:") for k in keys)
    assert cache.model_key(old) == cache.model_key(old)  # type: ignore[arg-type]
    assert cache.model_key(None) == NO_MODEL


class _HeldWrites:
    """A cache backend whose write-backs wait until :attr:`release` is set (or fail with
    ``fail``), over a real backend."""

    def __init__(self, inner: Any, fail: Exception | None = None) -> None:
        self.inner = inner
        self.release = asyncio.Event()
        self.fail = fail
        self.stored: list[int] = []

    async def lookup(self, wanted: Any, model: str) -> Any:
        return await self.inner.lookup(wanted, model)

    async def put(self, entries: Any, model: str) -> int:
        await self.release.wait()
        if self.fail is not None:
            raise self.fail
        n = int(await self.inner.put(entries, model))
        self.stored.append(n)
        return n


@pytest.mark.anyio
@pytest.mark.parametrize("kind", ["in-process", "redis"])
async def test_the_answer_does_not_wait_for_its_write_back_and_is_never_stale_meanwhile(
    kind: str, actor_path: Path
) -> None:
    policy = OnnxPolicy(actor_path)
    async for store in _stores(kind):
        backend = _HeldWrites(backend_for(store))
        cache = ForecastCache(backend)  # type: ignore[arg-type]
        calls: list[float] = []
        await store.ingest([_fix(m) for m in range(0, 11 * 60, 6)], now_s=time.time())
        # Answered while its write-back is still held back.
        (first,) = await asyncio.wait_for(
            cache.forecasts([(MMSI, 4)], policy=policy, observe_inference_s=calls.append), 30
        )
        assert first is not None and len(calls) == 4 and backend.stored == []
        # Asked again before the write lands: the same answer, no second rollout.
        (again,) = await cache.forecasts(
            [(MMSI, 4)], policy=policy, observe_inference_s=calls.append
        )
        assert again == first and len(calls) == 4
        # A report arrives: the answer starts from it, not from the forecast in flight.
        (outcome,) = await store.ingest([_fix(11 * 60)], now_s=time.time())
        assert outcome.result.value == "stored"
        (new,) = await cache.forecasts([(MMSI, 4)], policy=policy, observe_inference_s=calls.append)
        assert new is not None and len(calls) == 8
        assert orjson.loads(new.body)["origin"]["timestamp"] == format_timestamp(T0 + 60 * 11 * 60)
        # Released: the store refuses the stale write and keeps the current one.
        backend.release.set()
        await cache.drain()
        assert sorted(backend.stored) == [0, 1]
        (hit,) = await backend.inner.lookup([(MMSI, 4)], cache.model_key(policy))
        assert hit is not None and hit.hit == new
        assert not cache._in_flight


@pytest.mark.anyio
async def test_a_failed_write_back_costs_only_a_recomputation(actor_path: Path) -> None:
    from service.errors import StoreUnavailableError

    policy = OnnxPolicy(actor_path)
    store = InProcessWindowStore(WindowPolicy())
    backend = _HeldWrites(backend_for(store), fail=StoreUnavailableError("Redis went away"))
    cache = ForecastCache(backend)  # type: ignore[arg-type]
    await store.ingest([_fix(m) for m in range(0, 11 * 60, 6)], now_s=time.time())
    (first,) = await cache.forecasts([(MMSI, 4)], policy=policy)
    backend.release.set()
    await cache.drain()  # the failure is absorbed, nothing is left in flight
    assert not cache._in_flight and not cache._writes
    calls: list[float] = []
    (again,) = await cache.forecasts([(MMSI, 4)], policy=policy, observe_inference_s=calls.append)
    assert again == first and len(calls) == 4  # recomputed, the same answer
    await cache.drain()
