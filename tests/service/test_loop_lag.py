"""The event-loop lag probe: a loop held by blocking work shows as lag, an idle one does not."""

from __future__ import annotations

import asyncio
import time

import pytest

from service.metrics import Metrics
from service.resources import probe_loop_lag

pytestmark = pytest.mark.anyio


@pytest.fixture()
def anyio_backend() -> str:
    return "asyncio"


async def test_a_held_loop_shows_as_lag_and_the_probe_stops() -> None:
    metrics = Metrics()
    stopping = asyncio.Event()
    task = asyncio.create_task(probe_loop_lag(metrics, stopping, interval_s=0.01))
    await asyncio.sleep(0.05)  # idle probes
    time.sleep(0.12)  # the loop held for 120 ms, as a long rollout would
    await asyncio.sleep(0.03)
    stopping.set()
    await asyncio.wait_for(task, 1)

    def sample(suffix: str, **labels: str) -> float:
        value = metrics.registry.get_sample_value(f"vts_event_loop_lag_seconds{suffix}", labels)
        assert value is not None
        return value

    count = sample("_count")
    assert count >= 4
    assert sample("_sum") >= 0.1  # the held stretch, less the timer's own interval
    assert sample("_bucket", le="0.05") < count  # that one probe was late by over 50 ms
    assert sample("_bucket", le="0.01") >= 2  # the idle ones were not
