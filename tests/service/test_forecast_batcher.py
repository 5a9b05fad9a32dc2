"""Concurrent single-vessel forecasts are computed together, with the same answers."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from service.forecast_batcher import ForecastBatcher
from service.forecasting import forecast_tracks
from service.predictor import OnnxPolicy
from service.window_store import Track

pytestmark = pytest.mark.anyio


def track(mmsi: int, hours: float, turn: float) -> Track:
    t = 1_593_475_200 + np.arange(0, hours * 3600 + 1, 300, dtype=np.float64)
    k = np.arange(t.size)
    nan = np.full(t.size, np.nan)
    return Track(
        mmsi=mmsi,
        t_s=t,
        lat_deg=40.0 + 0.004 * k,
        lon_deg=-73.0 + 0.003 * k + turn * k**2,
        sog_kn=nan,
        cog_deg=nan,
        heading_deg=nan,
        vessel_type=None,
        nav_status=None,
    )


async def test_concurrent_requests_share_one_rollout(actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    sizes: list[int] = []
    batcher = ForecastBatcher(observe_batch_size=sizes.append)
    tracks = [track(367_000_000 + i, 11 if i % 3 else 0.5, 1e-5 * i) for i in range(7)]
    got = await asyncio.gather(
        *(batcher.forecast(t, policy=policy, horizon_h=3) for t in tracks),
        batcher.forecast(tracks[0], policy=policy, horizon_h=2),
    )
    assert sorted(sizes) == [1, 7]  # one batch per horizon
    alone = forecast_tracks(tracks=tracks, policy=policy, horizon_h=3)
    assert list(got[:7]) == alone
    assert [f.method.value for f in got[:3]] == ["stay-put", "cnn-ppo", "cnn-ppo"]
    assert got[7].points == alone[0].points[:2]
    # A lone request is answered without waiting for company.
    single = await asyncio.wait_for(batcher.forecast(tracks[1], policy=policy, horizon_h=3), 1)
    assert single == alone[1] and sizes[-1] == 1


async def test_errors_reach_every_waiting_request() -> None:
    batcher = ForecastBatcher()
    bad = track(367_000_001, 1, 0.0)
    with pytest.raises(ValueError, match="horizon_h"):
        await asyncio.gather(batcher.forecast(bad, policy=None, horizon_h=9))
    ok = await batcher.forecast(bad, policy=None, horizon_h=1)
    assert ok.method.value == "constant-velocity"
