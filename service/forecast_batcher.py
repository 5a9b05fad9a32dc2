"""Coalescing of concurrent single-vessel forecasts into one batched rollout.

Many consoles asking for one vessel each at the same moment would otherwise cost one rollout (four
ONNX calls and four feature builds) per request. Requests that arrive while the event loop is busy
are gathered and computed together on the next loop iteration with
:func:`service.forecasting.forecast_tracks`, so the batch grows with the load and adds no wait
when the service is idle (a lone request is computed on the very next iteration).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field

from service.forecasting import Forecast, ServingPolicy, forecast_tracks
from service.window_store import Track


@dataclass
class _Pending:
    track: Track
    horizon_h: int
    future: asyncio.Future[Forecast]


@dataclass
class ForecastBatcher:
    """Gathers single forecasts of one event loop; see the module docstring."""

    max_batch: int = 256
    """Most vessels computed together (a larger backlog is split)."""
    observe_batch_size: Callable[[int], None] | None = None
    """Called with the size of every batch computed (metrics, tests)."""
    _pending: list[_Pending] = field(default_factory=list)
    _policy: ServingPolicy | None = None
    _observe_inference_s: Callable[[float], None] | None = None
    _scheduled: bool = False

    async def forecast(
        self,
        track: Track,
        *,
        policy: ServingPolicy | None,
        horizon_h: int,
        observe_inference_s: Callable[[float], None] | None = None,
    ) -> Forecast:
        """The forecast of one stored window, computed with whatever else is waiting."""
        loop = asyncio.get_running_loop()
        if self._pending and policy is not self._policy:
            self._flush()  # a different model (tests swap it): never mix two in one batch
        self._policy = policy
        self._observe_inference_s = observe_inference_s
        future: asyncio.Future[Forecast] = loop.create_future()
        self._pending.append(_Pending(track, horizon_h, future))
        if not self._scheduled:
            self._scheduled = True
            loop.call_soon(self._flush)
        return await future

    def _flush(self) -> None:
        self._scheduled = False
        pending, self._pending = self._pending, []
        by_horizon: dict[int, list[_Pending]] = {}
        for item in pending:
            by_horizon.setdefault(item.horizon_h, []).append(item)
        for horizon_h, items in by_horizon.items():
            for lo in range(0, len(items), self.max_batch):
                chunk = items[lo : lo + self.max_batch]
                if self.observe_batch_size is not None:
                    self.observe_batch_size(len(chunk))
                try:
                    forecasts = forecast_tracks(
                        tracks=[p.track for p in chunk],
                        policy=self._policy,
                        horizon_h=horizon_h,
                        observe_inference_s=self._observe_inference_s,
                    )
                except Exception as exc:  # handed to every waiting request, raised there
                    for p in chunk:
                        if not p.future.done():
                            p.future.set_exception(exc)
                    continue
                for p, f in zip(chunk, forecasts, strict=True):
                    if not p.future.done():
                        p.future.set_result(f)
