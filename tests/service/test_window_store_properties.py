"""Property tests of the window rules (in-process store; the contract suite ties Redis to it)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.report_validation import Fix
from service.window_store import InProcessWindowStore, WindowPolicy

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


def window(fixes: list[Fix]) -> list[int]:
    store = InProcessWindowStore(POLICY)
    out = asyncio.run(store.ingest(fixes, now_s=time.time()))
    assert all(o.result.accepted for o in out), [o.reason for o in out if not o.result.accepted]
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
    assert window(shuffled) == in_order
    latest = fixes[-1].t_s
    # The latest fix is kept, one fix per 300 s slot, nothing before the fix that covers the start.
    assert in_order[-1] == latest
    slots = [t // POLICY.resolution_s for t in in_order]
    assert len(set(slots)) == len(slots)
    assert sum(t <= latest - POLICY.window_s for t in in_order) <= 1
    assert in_order == sorted(in_order)
