"""Background loops stop even when a cancellation is swallowed inside a call (as a Redis command
interrupted mid-reconnect can do): the stop flag ends the loop, the bounded wait ends shutdown."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from service.background import stop_background
from service.verification import ForecastVerifier


async def _stubborn(release: asyncio.Event) -> None:
    """A loop that swallows every cancellation (``release`` only lets the test clean up)."""
    while not release.is_set():
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.sleep(0.05)


def test_stop_background_is_bounded_when_the_cancellation_is_swallowed() -> None:
    async def main() -> float:
        release = asyncio.Event()
        task = asyncio.create_task(_stubborn(release), name="stubborn")
        await asyncio.sleep(0)
        t0 = time.monotonic()
        await stop_background(task, timeout_s=0.2)
        took = time.monotonic() - t0
        assert not task.done()  # it is still turning: the wait gave up, shutdown goes on
        release.set()
        await task
        return took

    took = asyncio.run(main())
    assert took < 2.0


def test_stop_background_raises_the_loops_own_error() -> None:
    async def broken() -> None:
        raise RuntimeError("boom")

    async def main() -> None:
        task = asyncio.create_task(broken())
        await asyncio.sleep(0)
        try:
            await stop_background(task)
        except RuntimeError as exc:
            assert str(exc) == "boom"
        else:
            raise AssertionError("the loop's own error was lost")

    asyncio.run(main())


def test_the_verifier_stops_when_its_cycle_swallows_the_cancellation() -> None:
    """The verifier's loop ends at its next turn on the stop flag, well before the bound."""
    verifier: Any = ForecastVerifier.__new__(ForecastVerifier)
    verifier.interval_s = 0.05
    verifier._task = None
    verifier._stopping = False
    verifier.recalibration = None
    cycles = 0

    async def run_once() -> int:
        nonlocal cycles
        cycles += 1
        with contextlib.suppress(asyncio.CancelledError):  # a store call that swallows it
            await asyncio.sleep(0.2)
        return 0

    verifier.run_once = run_once

    async def main() -> float:
        verifier.start()
        while cycles == 0:
            await asyncio.sleep(0.01)
        t0 = time.monotonic()
        await verifier.stop()
        return time.monotonic() - t0

    took = asyncio.run(main())
    assert took < 1.0  # the flag ended it; the 5 s bound was not needed
