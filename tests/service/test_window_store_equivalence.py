"""The Redis window script and the in-process store agree on random report streams.

Random streams of several vessels (out of order, duplicates, conflicts, jumps, course flips,
reports older than the window), applied in random calls, must give the same outcome for every
report and the same windows in both stores, and the Redis generation must change exactly when
a call stores something.
"""

from __future__ import annotations

import asyncio
import itertools
import time

import numpy as np
import pytest
import redis
from hypothesis import given, settings
from hypothesis import strategies as st

from service.report_validation import Fix
from service.window_store import InProcessWindowStore, RedisWindowStore, WindowPolicy
from tests.service.stores import REDIS_URL, delete_prefix, test_prefix

pytestmark = pytest.mark.redis

POLICY = WindowPolicy(window_s=3_600, resolution_s=300, ttl_s=86_400)
T0 = 1_593_475_200


def stream(seed: int, n: int) -> list[Fix]:
    rng = np.random.default_rng(seed)
    out: list[Fix] = []
    for _ in range(n):
        v = int(rng.integers(3))
        kind = rng.random()
        # Mostly in time order (60 s apart, jittered by up to 20 min), now and then far back.
        t = T0 + 60 * len(out) + int(rng.integers(-1200, 1200))
        if kind > 0.95:
            t -= 2 * 3600
        if 0.2 <= kind < 0.35 and out:  # within 10 s of an earlier report (a course flip?)
            t = out[int(rng.integers(len(out)))].t_s + int(rng.integers(1, 10))
        lat = 40.0 + v + (t - T0) * 1e-5  # about 4 kn north
        cog = None
        if kind < 0.1 and out:  # repeat or move an earlier report
            prev = out[int(rng.integers(len(out)))]
            moved = rng.random() < 0.5
            out.append(Fix(prev.mmsi, prev.t_s, round(prev.lat_deg + 1e-4 * moved, 7), -73.0))
            continue
        if kind < 0.2:
            lat += 0.5  # a jump
        elif kind < 0.35:
            cog = float(rng.choice([0.0, 180.0]))  # flips with close neighbours
        out.append(Fix(367_000_000 + v, t, round(lat, 7), -73.0, cog_deg=cog))
    return out


async def apply_both(fixes: list[Fix], cuts: list[int], one_by_one: bool) -> None:
    prefix = test_prefix()
    red = RedisWindowStore.from_url(REDIS_URL, prefix=prefix, policy=POLICY)
    mem = InProcessWindowStore(POLICY)
    client = redis.Redis.from_url(REDIS_URL)
    try:
        now = time.time()
        bounds = sorted({0, len(fixes), *(c % (len(fixes) + 1) for c in cuts)})
        if one_by_one:  # one or two fixes per call take the script's other path
            bounds = list(range(len(fixes) + 1))
        for lo, hi in itertools.pairwise(bounds):
            part = fixes[lo:hi]
            gens = {m: client.hget(red.forecast_key(m), "g") for m in {f.mmsi for f in part}}
            got_red = await red.ingest(part, now_s=now)
            got_mem = await mem.ingest(part, now_s=now)
            assert got_red == got_mem, (lo, hi)
            for m in gens:
                stored = any(
                    f.mmsi == m and o.result.value == "stored"
                    for f, o in zip(part, got_red, strict=True)
                )
                after = client.hget(red.forecast_key(m), "g")
                assert (after != gens[m]) == stored
        mmsis = sorted({f.mmsi for f in fixes})
        w_red, w_mem = await red.windows(mmsis), await mem.windows(mmsis)
        assert sorted(w_red) == sorted(w_mem)
        for m in w_red:
            assert np.array_equal(w_red[m].t_s, w_mem[m].t_s)
            assert np.array_equal(w_red[m].lat_deg, w_mem[m].lat_deg)
            assert np.array_equal(w_red[m].cog_deg, w_mem[m].cog_deg, equal_nan=True)
    finally:
        await red.aclose()
        client.close()
        await delete_prefix(REDIS_URL, prefix)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 160),
    cuts=st.lists(st.integers(0, 200), max_size=4),
    one_by_one=st.booleans(),
)
def test_redis_script_matches_the_in_process_store(
    seed: int, n: int, cuts: list[int], one_by_one: bool
) -> None:
    asyncio.run(apply_both(stream(seed, n), cuts, one_by_one))


def live_stream(seed: int, n: int) -> list[Fix]:
    """A live feed: three vessels reporting every 5-40 s in time order (so most reports fall in
    the latest fix's slot and the window's head is cut as it slides), with jumps and course
    flips now and then."""
    rng = np.random.default_rng(seed)
    out: list[Fix] = []
    t = [T0, T0, T0]
    for _ in range(n):
        v = int(rng.integers(3))
        t[v] += int(rng.integers(5, 40))
        lat = 40.0 + v + (t[v] - T0) * 1e-5
        kind = rng.random()
        cog = float(rng.choice([0.0, 180.0])) if kind < 0.1 else None
        if 0.1 <= kind < 0.15:
            lat += 0.5
        out.append(Fix(367_000_000 + v, t[v], round(lat, 7), -73.0, cog_deg=cog))
    return out


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(100, 700))
def test_redis_script_matches_the_in_process_store_on_a_live_feed(seed: int, n: int) -> None:
    asyncio.run(apply_both(live_stream(seed, n), [], True))
