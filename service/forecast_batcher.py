"""Coalescing of concurrent single-vessel forecasts into one cache lookup and one batched rollout.

Many consoles asking for one vessel each at the same moment would otherwise cost one store round
trip and, for every forecast not cached, one rollout (four feature builds and four ONNX calls)
per request. Requests that arrive while the event loop is busy are gathered: a batch opened by
a request starts on a later loop iteration, once an iteration has passed in which no request
joined it (at most :data:`MAX_GATHER_HOPS` iterations), and then looks all of them up in one
round trip (:meth:`ForecastCache.forecasts`), which answers the cached ones and rolls the rest
out together. Requests arriving after it started form the next batch, so the batch grows with
the load, and a lone request on an idle service waits for one empty loop iteration (a few
microseconds), never for a timer.

Why wait for a quiet iteration, not only the next one: under load the requests of several
connections reach the batcher over a few consecutive iterations (each passes the middleware
and its dependencies first), so starting on the very next iteration split eight concurrent
requests into batches of 3.2 on average, against 7.7 now (one worker,
``reports/bench-service-gather/``); and a rollout of eight vessels costs 1.2-1.7 times what one
of one does (``reports/bench-forecast-path-ce613ed8/``: 2.8-4.6 against 2.3-2.7 ms CPU), so
the bigger batches cut the CPU per request by about a third.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from service.forecast_cache import ForecastCache, Served, Sink
from service.forecasting import ServingPolicy, validate_horizon

#: Most loop iterations a batch waits for more requests before it starts.
MAX_GATHER_HOPS: Final = 8


@dataclass
class _Pending:
    mmsi: int
    horizon_h: int
    future: asyncio.Future[Served | None]


@dataclass
class _Batch:
    cache: ForecastCache
    policy: ServingPolicy | None
    sink: Sink | None
    observe_inference_s: Callable[[float], None] | None
    items: list[_Pending] = field(default_factory=list)


@dataclass
class ForecastBatcher:
    """Gathers the single forecasts of one event loop; see the module docstring."""

    max_batch: int = 256
    """Most requests answered together (a larger backlog is split)."""
    observe_batch_size: Callable[[int], None] | None = None
    """Called with the size of every batch answered (metrics, tests)."""
    _open: _Batch | None = None
    _tasks: set[asyncio.Task[None]] = field(default_factory=set)

    async def forecast(
        self,
        mmsi: int,
        *,
        cache: ForecastCache,
        policy: ServingPolicy | None,
        horizon_h: int,
        sink: Sink | None = None,
        observe_inference_s: Callable[[float], None] | None = None,
    ) -> Served | None:
        """The forecast of one vessel, or None when it has no window.

        Store errors (e.g. StoreUnavailableError) are raised here, in every waiting request.
        """
        validate_horizon(horizon_h)
        loop = asyncio.get_running_loop()
        batch = self._open
        if batch is None or batch.cache is not cache or batch.policy is not policy:
            # A different store or model (tests swap them) never shares a batch.
            batch = self._open = _Batch(cache, policy, sink, observe_inference_s)
            loop.call_soon(self._start, batch)
        future: asyncio.Future[Served | None] = loop.create_future()
        batch.items.append(_Pending(mmsi, horizon_h, future))
        return await future

    def _start(self, batch: _Batch, seen: int = 0, hops: int = 0) -> None:
        """Start ``batch`` unless a request joined it since the last look (``seen`` of them
        then) and it has waited fewer than MAX_GATHER_HOPS iterations: then look again on the
        next iteration."""
        if self._open is batch and len(batch.items) > seen and hops < MAX_GATHER_HOPS:
            asyncio.get_running_loop().call_soon(self._start, batch, len(batch.items), hops + 1)
            return
        if self._open is batch:
            self._open = None
        for lo in range(0, len(batch.items), self.max_batch):
            chunk = batch.items[lo : lo + self.max_batch]
            task = asyncio.get_running_loop().create_task(self._run(batch, chunk))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _run(self, batch: _Batch, items: list[_Pending]) -> None:
        if self.observe_batch_size is not None:
            self.observe_batch_size(len(items))
        try:
            answers = await batch.cache.forecasts(
                [(p.mmsi, p.horizon_h) for p in items],
                policy=batch.policy,
                sink=batch.sink,
                observe_inference_s=batch.observe_inference_s,
            )
        except Exception as exc:  # handed to every waiting request, raised there
            for p in items:
                if not p.future.done():
                    p.future.set_exception(exc)
            return
        for p, answer in zip(items, answers, strict=True):
            if not p.future.done():
                p.future.set_result(answer)
