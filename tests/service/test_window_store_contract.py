"""One contract suite for both window stores: the in-process store and the real Redis store."""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import AsyncIterator
from dataclasses import replace

import numpy as np
import pytest
import redis.asyncio as aioredis

from service.core.geodesy import destination
from service.report_validation import Fix
from service.window_store import (
    RECORD_SIZE,
    SCRIPT_VESSELS,
    IngestResult,
    InProcessWindowStore,
    RedisWindowStore,
    WindowPolicy,
    WindowStore,
)
from tests.service.stores import (
    redis_cluster_store,
    redis_store,
)

pytestmark = pytest.mark.anyio
T0 = 1_593_475_200  # 2020-06-30T00:00:00Z: recorded data, far behind the server clock
MMSI = 367_000_001
POLICY = WindowPolicy(window_s=36_000, resolution_s=300, ttl_s=86_400)


@pytest.fixture()
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(
    params=[
        "inprocess",
        pytest.param("redis", marks=pytest.mark.redis),
        pytest.param("redis-cluster", marks=pytest.mark.redis),
    ]
)
async def store(request: pytest.FixtureRequest) -> AsyncIterator[WindowStore]:
    if request.param == "inprocess":
        yield InProcessWindowStore(POLICY)
        return
    if request.param == "redis-cluster":
        async for s in redis_cluster_store(request.getfixturevalue("redis_cluster_url"), POLICY):
            yield s
        return
    async for s in redis_store(POLICY):
        yield s


def track(n: int, *, dt_s: int = 10, speed_kn: float = 12.0, mmsi: int = MMSI, t0: int = T0):
    """A straight track heading 45 deg at ``speed_kn``: n fixes every ``dt_s`` seconds."""
    dist = speed_kn * 1.852 * np.arange(n) * dt_s / 3600.0
    lat, lon = destination(40.0, -73.0, 45.0, dist)
    return [
        Fix(
            mmsi=mmsi,
            t_s=t0 + i * dt_s,
            lat_deg=round(float(lat[i]), 7),
            lon_deg=round(float(lon[i]), 7),
            sog_kn=speed_kn,
            cog_deg=45.0,
            heading_deg=44,
            vessel_type=70,
            nav_status=0,
        )
        for i in range(n)
    ]


def now() -> float:
    return time.time()


async def test_unknown_vessel_has_no_window(store: WindowStore) -> None:
    assert await store.window(MMSI) is None
    assert await store.windows([MMSI, MMSI + 1]) == {}
    assert await store.ingest([], now_s=now()) == []


async def test_keeps_latest_fix_per_slot_and_the_latest_exactly(store: WindowStore) -> None:
    fixes = track(100, dt_s=10)  # 990 s: slots of 300 s starting at T0
    out = await store.ingest(fixes, now_s=now())
    assert all(o.result is IngestResult.STORED for o in out)
    win = await store.window(MMSI)
    assert win is not None
    # Slots [0,300) [300,600) [600,900) [900,990]: the last fix of each is kept.
    assert win.t_s.tolist() == [T0 + 290, T0 + 590, T0 + 890, T0 + 990]
    last = fixes[-1]
    assert win.lat_deg[-1] == last.lat_deg and win.lon_deg[-1] == last.lon_deg
    assert win.sog_kn[-1] == 12.0 and win.cog_deg[-1] == 45.0 and win.heading_deg[-1] == 44
    assert win.vessel_type == 70 and win.nav_status == 0


async def test_window_is_anchored_at_the_latest_report_not_the_clock(store: WindowStore) -> None:
    fixes = track(12 * 12 + 1, dt_s=300)  # 12 h of fixes, 5 min apart, in 2020
    await store.ingest(fixes, now_s=now())
    win = await store.window(MMSI)
    assert win is not None
    latest = fixes[-1].t_s
    assert win.t_s[-1] == latest
    assert win.t_s[0] == latest - POLICY.window_s  # exactly 10 h back, nothing older
    assert len(win) == POLICY.window_s // 300 + 1


async def test_out_of_order_arrival_gives_the_same_window(store: WindowStore) -> None:
    fixes = track(400, dt_s=37)
    shuffled = fixes[:]
    random.Random(4).shuffle(shuffled)
    out = await store.ingest(shuffled, now_s=now())
    assert all(o.result.accepted for o in out), {o.result for o in out}
    reference = InProcessWindowStore(POLICY)
    await reference.ingest(fixes, now_s=now())
    got, want = await store.window(MMSI), await reference.window(MMSI)
    assert got is not None and want is not None
    np.testing.assert_array_equal(got.t_s, want.t_s)
    np.testing.assert_array_equal(got.lat_deg, want.lat_deg)
    assert np.all(np.diff(got.t_s) > 0)
    assert {o.result for o in out} >= {IngestResult.STORED, IngestResult.SUPERSEDED}


async def test_reports_older_than_the_window_are_rejected_with_a_reason(
    store: WindowStore,
) -> None:
    base = track(1, speed_kn=0.1)[0]
    start, older, oldest, latest = (replace(base, t_s=T0 + dt) for dt in (-200, -300, -400, 36_000))
    await store.ingest([latest, older], now_s=now())
    # 40,300 s before the latest: kept, the window's start (36,000 s back) is interpolated from it.
    (kept,) = await store.ingest([start], now_s=now())
    assert kept.result is IngestResult.STORED
    win = await store.window(MMSI)
    assert win is not None and win.t_s.tolist() == [start.t_s, latest.t_s]
    for fix in (older, oldest):
        (out,) = await store.ingest([fix], now_s=now())
        assert out.result is IngestResult.TOO_OLD
        assert out.reason is not None and f"{latest.t_s - fix.t_s} s older" in out.reason


async def test_duplicates_are_idempotent_and_conflicts_rejected(store: WindowStore) -> None:
    fixes = track(3, dt_s=400)
    await store.ingest(fixes, now_s=now())
    again = await store.ingest([fixes[1], replace(fixes[1], sog_kn=3.0)], now_s=now())
    assert [o.result for o in again] == [IngestResult.DUPLICATE, IngestResult.DUPLICATE]
    moved = replace(fixes[1], lat_deg=fixes[1].lat_deg + 0.001)
    (conflict,) = await store.ingest([moved], now_s=now())
    assert conflict.result is IngestResult.CONFLICT and "different position" in str(conflict.reason)
    win = await store.window(MMSI)
    assert win is not None and len(win) == 3 and win.sog_kn[1] == 12.0


async def test_position_jumps_are_rejected_against_both_neighbours(store: WindowStore) -> None:
    a, b = track(2, dt_s=1200)
    await store.ingest([a, b], now_s=now())
    # 0.5 deg north of a, 60 s later: ~1,800 kn from a.
    jump = replace(a, t_s=a.t_s + 600, lat_deg=a.lat_deg + 0.5)
    (out,) = await store.ingest([jump], now_s=now())
    assert out.result is IngestResult.JUMP
    assert out.reason is not None and "position jump" in out.reason and "limit 30 kn" in out.reason
    # 5.6 km south of a 10 min later (18 kn) but 12 km from b 10 min before it (39 kn): a jump
    # against the next fix.
    near_a = replace(a, t_s=a.t_s + 600, lat_deg=a.lat_deg - 0.05)
    (out2,) = await store.ingest([near_a], now_s=now())
    assert out2.result is IngestResult.JUMP and "2020-06-30T00:20:00Z" in str(out2.reason)
    # A fix on the line between them is accepted.
    mid = replace(
        a, t_s=a.t_s + 600, lat_deg=(a.lat_deg + b.lat_deg) / 2, lon_deg=(a.lon_deg + b.lon_deg) / 2
    )
    (out3,) = await store.ingest([mid], now_s=now())
    assert out3.result is IngestResult.STORED
    win = await store.window(MMSI)
    assert win is not None and win.t_s.tolist() == [a.t_s, a.t_s + 600, b.t_s]


async def test_jump_reasons_agree_between_stores(store: WindowStore) -> None:
    a = track(1)[0]
    jump = replace(a, t_s=a.t_s + 3600, lat_deg=a.lat_deg + 1.0)
    out = await store.ingest([a, jump], now_s=now())
    reference = await InProcessWindowStore(POLICY).ingest([a, jump], now_s=now())
    assert out == reference
    assert "implies 60.0 kn" in str(out[1].reason)


async def test_several_vessels_in_one_batch_and_counting(store: WindowStore) -> None:
    batch = [f for k in range(5) for f in track(20, dt_s=60, mmsi=MMSI + k)]
    random.Random(0).shuffle(batch)
    out = await store.ingest(batch, now_s=now())
    assert len(out) == len(batch) and all(o.result.accepted for o in out)
    wins = await store.windows([MMSI + 4, MMSI, MMSI + 99, MMSI])
    assert sorted(wins) == [MMSI, MMSI + 4]
    assert all(w.t_s[-1] == T0 + 19 * 60 for w in wins.values())
    assert await store.vessel_count(now_s=now()) == 5


async def test_a_batch_of_more_vessels_than_one_script_call_takes(store: WindowStore) -> None:
    """Vessels past SCRIPT_VESSELS go to further calls of the Redis script; each report's
    outcome is still its own (a jump and a duplicate among them) and in batch order."""
    n = SCRIPT_VESSELS * 2 + 7
    batch = [f for k in range(n) for f in track(3, dt_s=400, mmsi=MMSI + k)]
    random.Random(1).shuffle(batch)
    jump = replace(batch[5], t_s=batch[5].t_s + 30, lat_deg=batch[5].lat_deg + 0.5)
    batch += [batch[0], jump]
    out = await store.ingest(batch, now_s=now())
    reference = await InProcessWindowStore(POLICY).ingest(batch, now_s=now())
    assert out == reference
    assert [o.result for o in out[-2:]] == [IngestResult.DUPLICATE, IngestResult.JUMP]
    assert sum(o.result is IngestResult.STORED for o in out) == 3 * n
    wins = await store.windows([MMSI, MMSI + n - 1])
    assert sorted(len(w) for w in wins.values()) == [3, 3]
    assert await store.vessel_count(now_s=now()) == n


async def test_silent_vessels_expire() -> None:
    policy = replace(POLICY, ttl_s=1)
    for s in (InProcessWindowStore(policy),):
        await s.ingest(track(3), now_s=now())
        assert await s.vessel_count(now_s=now()) == 1
        assert await s.vessel_count(now_s=now() + 2) == 0


@pytest.mark.redis
async def test_redis_keys_are_hash_tagged_and_expire() -> None:
    policy = replace(POLICY, ttl_s=1)
    async for s in redis_store(policy):
        assert isinstance(s, RedisWindowStore)
        await s.ingest(track(3, dt_s=400), now_s=now())
        key = s.window_key(MMSI)
        assert key == f"{s.prefix}:{{{MMSI}}}:w"
        assert 0 < await s.client.ttl(key) <= 1
        assert await s.client.type(key) == b"string"  # the packed records, oldest first
        assert await s.client.strlen(key) == 3 * RECORD_SIZE
        assert 0 < await s.client.ttl(s.forecast_key(MMSI)) <= 1
        await asyncio.sleep(1.2)
        assert await s.window(MMSI) is None
        assert await s.vessel_count(now_s=now()) == 0


@pytest.fixture(params=["redis", "redis-cluster"])
async def redis_kind(request: pytest.FixtureRequest) -> AsyncIterator[RedisWindowStore]:
    """A Redis store on the plain server and one on the private Redis Cluster."""
    if request.param == "redis-cluster":
        url = request.getfixturevalue("redis_cluster_url")
        async for s in redis_cluster_store(url, POLICY):
            yield s
        return
    async for s in redis_store(POLICY):
        assert isinstance(s, RedisWindowStore)
        yield s


@pytest.mark.redis
async def test_redis_recovers_its_scripts_after_a_flush(redis_kind: RedisWindowStore) -> None:
    """Redis restarted (or failed over, on a Cluster) and lost its script cache."""
    s = redis_kind
    fixes = track(4, dt_s=400)
    await s.ingest(fixes[:2], now_s=now())
    assert await s.latest_fix_times([MMSI]) == {MMSI: float(T0 + 400)}
    await s.client.script_flush()
    out = await s.ingest(fixes[2:], now_s=now())
    assert [o.result for o in out] == [IngestResult.STORED] * 2
    win = await s.window(MMSI)
    assert win is not None and len(win) == 4
    await s.client.script_flush()
    assert await s.latest_fix_times([MMSI]) == {MMSI: float(T0 + 1_200)}
    assert (await s.windows([MMSI]))[MMSI].t_s[-1] == T0 + 1_200


def test_script_calls_keep_to_one_hash_slot_on_a_cluster() -> None:
    """On a plain Redis the vessels go in runs of SCRIPT_VESSELS, in order; on a Cluster each
    call's vessels share a slot, and every vessel is in exactly one call."""
    from redis.crc import key_slot

    mmsis = [MMSI + k for k in range(3 * SCRIPT_VESSELS)] + [MMSI]  # a vessel twice
    plain = RedisWindowStore(aioredis.Redis(), prefix="p")
    assert plain.script_groups(mmsis) == [
        list(range(lo, min(lo + SCRIPT_VESSELS, len(mmsis))))
        for lo in range(0, len(mmsis), SCRIPT_VESSELS)
    ]
    store = RedisWindowStore(plain.client, prefix="p")
    store.cluster = True
    groups = store.script_groups(mmsis)
    assert sorted(k for g in groups for k in g) == list(range(len(mmsis)))
    for group in groups:
        assert 1 <= len(group) <= SCRIPT_VESSELS
        assert len({key_slot(store.window_key(mmsis[k]).encode()) for k in group}) == 1
        assert len({key_slot(store.forecast_key(mmsis[k]).encode()) for k in group}) == 1
    assert [0, len(mmsis) - 1] in groups  # the same vessel twice: one slot, one call


async def test_course_flips_within_seconds_are_rejected(store: WindowStore) -> None:
    a = track(1)[0]
    flip = replace(a, t_s=a.t_s + 5, cog_deg=180.5)  # 135.5 deg from 45 deg within 5 s
    later = replace(a, t_s=a.t_s + 60, cog_deg=180.5)  # the same turn a minute later is fine
    out = await store.ingest([a, flip, later], now_s=now())
    assert [o.result for o in out] == [
        IngestResult.STORED,
        IngestResult.COURSE_FLIP,
        IngestResult.STORED,
    ]
    assert "course flip: COG differs by 135.5 deg" in str(out[1].reason)


async def test_neighbours_beyond_an_hour_are_not_compared(store: WindowStore) -> None:
    a = track(1)[0]
    # 1.5 deg away after 2 h: 45 kn, but after a gap that splits a voyage the track starts afresh.
    far = replace(a, t_s=a.t_s + 7200, lat_deg=a.lat_deg + 1.5)
    out = await store.ingest([a, far], now_s=now())
    assert [o.result for o in out] == [IngestResult.STORED, IngestResult.STORED]


@pytest.mark.redis
@pytest.mark.parametrize("later", [1, 5], ids=["one-fix", "many-fixes"])
async def test_redis_reads_and_rewrites_a_window_kept_as_a_sorted_set(later: int) -> None:
    """A window an earlier version kept as a sorted set (score = report second, member = the
    packed record) is read as it is, and the vessel's next ingest call, in either path of the
    script, rewrites it as the string with the new fixes applied."""
    async for s in redis_store(POLICY):
        assert isinstance(s, RedisWindowStore)
        fixes = track(6 + later, dt_s=400)
        await s.ingest(fixes[:6], now_s=now())
        key = s.window_key(MMSI)
        packed = await s.client.get(key)
        assert packed is not None
        members = [packed[k : k + RECORD_SIZE] for k in range(0, len(packed), RECORD_SIZE)]
        await s.client.delete(key)
        await s.client.zadd(key, {m: f.t_s for m, f in zip(members, fixes, strict=False)})
        await s.client.expire(key, POLICY.ttl_s)
        old = await s.window(MMSI)
        assert old is not None and list(old.t_s) == [f.t_s for f in fixes[:6]]
        out = await s.ingest(fixes[6:], now_s=now())
        assert [o.result for o in out] == [IngestResult.STORED] * later
        assert await s.client.type(key) == b"string"
        expected = InProcessWindowStore(POLICY)
        await expected.ingest(fixes, now_s=now())
        win, want = await s.window(MMSI), await expected.window(MMSI)
        assert win is not None and want is not None
        assert list(win.t_s) == list(want.t_s) and len(win.t_s) > 6


def test_many_from_records_decodes_each_vessel_as_one_at_a_time() -> None:
    """Several vessels' records decoded at once (the forecast cache's lookup) give each vessel
    what decoding its own records gives: the arrays, and the latest reported vessel type and
    navigational status, with vessels that never reported one, and vessels with no records,
    among them (any order)."""
    from service.window_store import RECORD_DTYPE, Track, encode_fix

    rng = random.Random(11)
    for _trial in range(200):
        n_vessels = rng.randint(0, 6)
        blobs: list[bytes] = []
        counts: list[int] = []
        for v in range(n_vessels):
            n = rng.choice([0, 0, 1, 2, 5])
            fixes = [
                Fix(
                    mmsi=100_000_000 + v,
                    t_s=1_700_000_000 + 60 * k,
                    lat_deg=40.0 + 0.01 * k,
                    lon_deg=-74.0,
                    sog_kn=rng.choice([None, 5.5]),
                    vessel_type=rng.choice([None, None, 30, 70]),
                    nav_status=rng.choice([None, None, 0, 5]),
                )
                for k in range(n)
            ]
            blobs.append(b"".join(encode_fix(f) for f in fixes))
            counts.append(n)
        records = np.frombuffer(b"".join(blobs), dtype=RECORD_DTYPE)
        mmsis = [100_000_000 + v for v in range(n_vessels)]
        together = Track.many_from_records(mmsis, records, counts)
        for mmsi, blob, track in zip(mmsis, blobs, together, strict=True):
            alone = Track.from_records(mmsi, np.frombuffer(blob, dtype=RECORD_DTYPE))
            decoded = list(np.frombuffer(blob, dtype=RECORD_DTYPE))
            types = [int(r["vessel_type"]) for r in decoded if r["vessel_type"] != 0xFFFF]
            status = [int(r["nav_status"]) for r in decoded if r["nav_status"] != 0xFF]
            assert track.vessel_type == (types[-1] if types else None)
            assert track.nav_status == (status[-1] if status else None)
            assert (track.vessel_type, track.nav_status) == (alone.vessel_type, alone.nav_status)
            for name in ("t_s", "lat_deg", "lon_deg", "sog_kn", "cog_deg", "heading_deg"):
                assert np.array_equal(getattr(track, name), getattr(alone, name), equal_nan=True)


@pytest.mark.redis
async def test_redis_tells_who_reported_since_and_their_latest_fix_times(
    redis_kind: RedisWindowStore,
) -> None:
    """What ``vts verify`` reads instead of the whole windows: the vessels an ingest took
    reports of after a server time (the vessel index), and each one's latest stored fix time,
    also from a window an earlier release kept as a sorted set; unknown vessels left out."""
    for s in (redis_kind,):
        many = SCRIPT_VESSELS + 3  # more vessels than one script call takes
        first = [f for m in range(many) for f in track(3, dt_s=400, mmsi=MMSI + m)]
        await s.ingest(first, now_s=1_000.0)
        late = track(5, dt_s=400, mmsi=MMSI + many)
        await s.ingest(late, now_s=2_000.0)
        heard = await s.heard_since(-float("inf"))
        assert heard == {**{MMSI + m: 1_000.0 for m in range(many)}, MMSI + many: 2_000.0}
        assert await s.heard_since(1_000.0) == {MMSI + many: 2_000.0}
        assert await s.heard_since(2_000.0) == {}
        times = await s.latest_fix_times([*heard, 999_999_999])
        assert times == {
            **{MMSI + m: float(T0 + 800) for m in range(many)},
            MMSI + many: float(T0 + 1_600),
        }
        key = s.window_key(MMSI)
        packed = await s.client.get(key)
        members = [packed[k : k + RECORD_SIZE] for k in range(0, len(packed), RECORD_SIZE)]
        await s.client.delete(key)
        await s.client.zadd(key, {m: T0 + 400 * k for k, m in enumerate(members)})
        assert (await s.latest_fix_times([MMSI]))[MMSI] == float(T0 + 800)
        assert await s.latest_fix_times([]) == {}
