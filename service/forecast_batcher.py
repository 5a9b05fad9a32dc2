"""Coalescing of concurrent single-vessel forecasts into one store read and one batched rollout.

Many consoles asking for one vessel each at the same moment would otherwise cost one store round
trip and one rollout (four feature builds and four ONNX calls) per request. Requests that arrive
while the event loop is busy are gathered: the next loop iteration reads all their windows in one
pipeline (:meth:`WindowStore.windows`) and rolls them out together with
:func:`service.forecasting.forecast_tracks`. Requests arriving meanwhile form the next batch, so
the batch grows with the load and a lone request on an idle service waits for nobody.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field

from service.forecasting import Forecast, ServingPolicy, forecast_tracks
from service.window_store import WindowStore


@dataclass
class _Pending:
    mmsi: int
    horizon_h: int
    future: asyncio.Future[Forecast | None]


@dataclass
class _Batch:
    store: WindowStore
    policy: ServingPolicy | None
    observe_inference_s: Callable[[float], None] | None
    items: list[_Pending] = field(default_factory=list)


@dataclass
class ForecastBatcher:
    """Gathers the single forecasts of one event loop; see the module docstring."""

    max_batch: int = 256
    """Most vessels computed together (a larger backlog is split)."""
    observe_batch_size: Callable[[int], None] | None = None
    """Called with the size of every batch computed (metrics, tests)."""
    _open: _Batch | None = None
    _tasks: set[asyncio.Task[None]] = field(default_factory=set)

    async def forecast(
        self,
        mmsi: int,
        *,
        store: WindowStore,
        policy: ServingPolicy | None,
        horizon_h: int,
        observe_inference_s: Callable[[float], None] | None = None,
    ) -> Forecast | None:
        """The forecast of one vessel from ``store``, or None when it has no window.

        Store errors (e.g. StoreUnavailableError) are raised here, in every waiting request.
        """
        loop = asyncio.get_running_loop()
        batch = self._open
        if batch is None or batch.store is not store or batch.policy is not policy:
            # A different store or model (tests swap them) never shares a batch.
            batch = self._open = _Batch(store, policy, observe_inference_s)
            loop.call_soon(self._start, batch)
        future: asyncio.Future[Forecast | None] = loop.create_future()
        batch.items.append(_Pending(mmsi, horizon_h, future))
        return await future

    def _start(self, batch: _Batch) -> None:
        if self._open is batch:
            self._open = None
        task = asyncio.get_running_loop().create_task(self._run(batch))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run(self, batch: _Batch) -> None:
        items = batch.items
        try:
            windows = await batch.store.windows([p.mmsi for p in items])
        except Exception as exc:  # handed to every waiting request, raised there
            for p in items:
                if not p.future.done():
                    p.future.set_exception(exc)
            return
        by_horizon: dict[int, list[_Pending]] = {}
        for p in items:
            if p.mmsi in windows:
                by_horizon.setdefault(p.horizon_h, []).append(p)
            elif not p.future.done():
                p.future.set_result(None)
        for horizon_h, known in by_horizon.items():
            for lo in range(0, len(known), self.max_batch):
                chunk = known[lo : lo + self.max_batch]
                if self.observe_batch_size is not None:
                    self.observe_batch_size(len(chunk))
                try:
                    forecasts = forecast_tracks(
                        tracks=[windows[p.mmsi] for p in chunk],
                        policy=batch.policy,
                        horizon_h=horizon_h,
                        observe_inference_s=batch.observe_inference_s,
                    )
                except Exception as exc:
                    for p in chunk:
                        if not p.future.done():
                            p.future.set_exception(exc)
                    continue
                for p, f in zip(chunk, forecasts, strict=True):
                    if not p.future.done():
                        p.future.set_result(f)
