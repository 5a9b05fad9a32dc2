"""Property tests of the window rules (in-process store; the contract suite ties Redis to it)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.report_validation import Fix
from service.window_store import IngestResult, InProcessWindowStore, WindowPolicy

POLICY = WindowPolicy(window_s=7_200, resolution_s=300, ttl_s=86_400)
T0 = 1_593_475_200


def fixes_of(gaps_s: list[int], speed_kn: float) -> list[Fix]:
    """A straight northbound track at ``speed_kn`` with the given gaps between reports."""
    t = T0 + np.cumsum([0, *gaps_s])
    lat = 40.0 + (t - T0) * speed_kn * 1.852 / 3600.0 / 111.2
    return [
        Fix(mmsi=367_000_001, t_s=int(a), lat_deg=round(float(b), 7), lon_deg=-73.0)
        for a, b in zip(t, lat, strict=True)
    ]


def window(fixes: list[Fix], *, late_old_refused: bool = False) -> list[int]:
    """The stored window's times after ingesting ``fixes`` in that order. Every fix must be
    accepted, except (``late_old_refused``, out-of-order arrival) one that arrives older than the
    window when a stored fix already covers the window's start: in time order that fix would have
    been superseded in its 300 s slot or pruned, so refusing it changes nothing stored."""
    store = InProcessWindowStore(POLICY)
    out = asyncio.run(store.ingest(fixes, now_s=time.time()))
    allowed = {IngestResult.TOO_OLD} if late_old_refused else set()
    refused = [o for o in out if not o.result.accepted and o.result not in allowed]
    assert not refused, [o.reason for o in refused]
    win = asyncio.run(store.window(fixes[0].mmsi))
    assert win is not None
    return [int(x) for x in win.t_s]


@settings(max_examples=60, deadline=None)
@given(
    gaps=st.lists(st.integers(1, 900), min_size=1, max_size=80),
    speed=st.floats(0.0, 25.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_arrival_order_does_not_change_the_window(gaps: list[int], speed: float, seed: int) -> None:
    fixes = fixes_of(gaps, speed)
    shuffled = list(np.random.default_rng(seed).permutation(np.array(fixes, dtype=object)))
    in_order = window(fixes)
    latest = fixes[-1].t_s
    start = latest - POLICY.window_s
    got = window(shuffled, late_old_refused=True)
    # Every fix after the window's start is the same whatever the arrival order; the one fix
    # at or before the start may be another (earlier) one or missing when late reports around
    # the start met the slot rule (service/window_store.py docstring; about 1 in 150 random
    # shuffles here).
    assert [t for t in got if t > start] == [t for t in in_order if t > start]
    assert sum(t <= start for t in got) <= 1
    # The latest fix is kept, one fix per 300 s slot, nothing before the fix that covers the start.
    assert in_order[-1] == latest
    slots = [t // POLICY.resolution_s for t in in_order]
    assert len(set(slots)) == len(slots)
    assert sum(t <= latest - POLICY.window_s for t in in_order) <= 1
    assert in_order == sorted(in_order)
