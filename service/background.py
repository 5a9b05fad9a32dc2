"""Stopping the service's background loops without letting one hold shutdown forever.

A loop is cancelled and awaited; but a cancellation can be swallowed inside a library call (a
Redis command interrupted while its client reconnects after an outage), and a loop that goes on
turning would then keep ``await task`` waiting for ever, and with it the app's shutdown (seen
once in the Redis-outage fault test). So the loops also check a stop flag at every turn, and the
wait is bounded: past ``timeout_s`` shutdown goes on with a warning.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

log = logging.getLogger("vts.background")

#: Longest a stopping loop is waited for (s).
STOP_TIMEOUT_S = 5.0


async def stop_background(task: asyncio.Task[None], *, timeout_s: float = STOP_TIMEOUT_S) -> None:
    """Cancel ``task`` and wait at most ``timeout_s`` for it to end (its own exception, other than
    the cancellation, is raised as ``await task`` would)."""
    task.cancel()
    done, _ = await asyncio.wait({task}, timeout=timeout_s)
    if not done:
        log.warning(
            "background task %s did not stop within %.1f s; shutdown goes on",
            task.get_name(),
            timeout_s,
        )
        return
    with contextlib.suppress(asyncio.CancelledError):
        await task
