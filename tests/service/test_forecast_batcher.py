"""Concurrent single-vessel forecasts share one cache lookup and one rollout, same answers."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from service.api.schemas import forecast_body
from service.errors import StoreUnavailableError
from service.forecast_batcher import MAX_GATHER_HOPS, ForecastBatcher
from service.forecast_cache import ForecastCache, PassThroughBackend
from service.forecasting import forecast_tracks
from service.predictor import OnnxPolicy
from service.window_store import InProcessWindowStore, Track

pytestmark = pytest.mark.anyio


def track(mmsi: int, hours: float, turn: float) -> Track:
    t = 1_593_475_200 + np.arange(0, hours * 3600 + 1, 300, dtype=np.float64)
    k = np.arange(t.size)
    nan = np.full(t.size, np.nan)
    return Track(
        mmsi=mmsi,
        t_s=t,
        lat_deg=40.0 + 0.004 * k,
        lon_deg=-73.0 + 0.003 * k + turn * k**2,
        sog_kn=nan,
        cog_deg=nan,
        heading_deg=nan,
        vessel_type=None,
        nav_status=None,
    )


class CountingStore(InProcessWindowStore):
    """Serves fixed windows and records every read."""

    def __init__(self, tracks: Sequence[Track]) -> None:
        super().__init__()
        self.tracks = {t.mmsi: t for t in tracks}
        self.reads: list[list[int]] = []

    async def windows(self, mmsis: Sequence[int]) -> dict[int, Track]:
        self.reads.append(list(mmsis))
        return {m: self.tracks[m] for m in mmsis if m in self.tracks}


async def test_concurrent_requests_share_one_read_and_one_rollout(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    sizes: list[int] = []
    batcher = ForecastBatcher(observe_batch_size=sizes.append)
    tracks = [track(367_000_000 + i, 11 if i % 3 else 0.5, 1e-5 * i) for i in range(7)]
    store = CountingStore(tracks)
    cache = ForecastCache(PassThroughBackend(store))

    def ask(mmsi: int, horizon_h: int) -> Any:
        return batcher.forecast(mmsi, cache=cache, policy=policy, horizon_h=horizon_h)

    got = await asyncio.gather(
        *(ask(t.mmsi, 3) for t in tracks), ask(tracks[0].mmsi, 2), ask(999_999_999, 3)
    )
    assert len(store.reads) == 1  # one store round trip for all nine requests
    assert sizes == [9]
    alone = forecast_tracks(tracks=tracks, policy=policy, horizon_h=3)
    assert [orjson.loads(g.body) for g in got[:7]] == [forecast_body(f) for f in alone]
    assert [f.method.value for f in alone[:3]] == ["stay-put", "cnn-ppo", "cnn-ppo"]
    assert [g.method for g in got[:3]] == ["stay-put", "cnn-ppo", "cnn-ppo"]
    two_h = orjson.loads(got[7].body)
    assert two_h["points"] == forecast_body(alone[0])["points"][:2]
    assert got[8] is None  # unknown vessel
    # A lone request is answered without waiting for company.
    single = await asyncio.wait_for(ask(tracks[1].mmsi, 3), 1)
    assert single is not None and orjson.loads(single.body) == forecast_body(alone[1])
    assert sizes[-1] == 1


async def test_errors_reach_every_waiting_request() -> None:
    class Down(CountingStore):
        async def windows(self, mmsis: Sequence[int]) -> dict[int, Track]:
            raise StoreUnavailableError("down")

    batcher = ForecastBatcher()
    down = ForecastCache(PassThroughBackend(Down([])))
    with pytest.raises(StoreUnavailableError):
        await asyncio.gather(
            *(batcher.forecast(m, cache=down, policy=None, horizon_h=1) for m in (1, 2))
        )
    cache = ForecastCache(PassThroughBackend(CountingStore([track(367_000_001, 1, 0.0)])))
    with pytest.raises(ValueError, match="horizon_h"):
        await batcher.forecast(367_000_001, cache=cache, policy=None, horizon_h=9)
    ok = await batcher.forecast(367_000_001, cache=cache, policy=None, horizon_h=1)
    assert ok is not None and ok.method == "constant-velocity"


async def test_requests_arriving_over_consecutive_iterations_share_a_batch() -> None:
    """Requests reaching the batcher a loop iteration apart (as concurrent HTTP requests do,
    each after its middleware) are gathered into one batch; a batch waits at most
    MAX_GATHER_HOPS iterations for more."""
    sizes: list[int] = []
    batcher = ForecastBatcher(observe_batch_size=sizes.append)
    tracks = [track(367_000_000 + i, 2, 0.0) for i in range(40)]
    store = CountingStore(tracks)
    cache = ForecastCache(PassThroughBackend(store))

    async def ask_after(iterations: int, mmsi: int) -> Any:
        for _ in range(iterations):
            await asyncio.sleep(0)
        return await batcher.forecast(mmsi, cache=cache, policy=None, horizon_h=1)

    got = await asyncio.gather(*(ask_after(i, t.mmsi) for i, t in enumerate(tracks[:5])))
    assert sizes == [5] and len(store.reads) == 1
    assert all(g is not None and g.method == "constant-velocity" for g in got)
    sizes.clear()
    # One new request every iteration for 40 iterations: not one endless batch.
    await asyncio.gather(*(ask_after(i, t.mmsi) for i, t in enumerate(tracks)))
    assert sum(sizes) == 40
    assert len(sizes) > 1 and max(sizes) <= MAX_GATHER_HOPS + 2
