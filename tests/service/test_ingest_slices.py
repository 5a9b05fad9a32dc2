"""Batches are stored in slices: same answers as one pass, every valid report kept, indices right,
forecasts answered between slices, and an outage after some slices says what was applied."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from service.api.deps import get_store
from service.app import create_app
from service.config import Settings
from service.errors import StoreUnavailableError
from service.report_validation import Fix
from service.window_store import IngestOutcome, InProcessWindowStore
from tests.service.stores import REDIS_URL, delete_prefix
from tests.service.test_api_positions import MMSI, report


def mixed_batch() -> list[Any]:
    """Three vessels interleaved, with every kind of rejection spread over the batch."""
    out: list[Any] = []
    for i in range(40):
        for v in range(3):
            out.append(report(i, mmsi=MMSI + v, lat=40.0 + v + i * 0.0028))
    out[5] = report(1, lat=91)  # sentinel
    out[17] = {"mmsi": MMSI, "lat": 40.0}  # schema: no timestamp, no lon
    out[30] = "not an object"
    out[44] = report(14, mmsi=MMSI + 2, lat=45.0)  # a jump
    out[64] = report(20, mmsi=MMSI + 1, lat=41.0 + 20 * 0.0028 + 1e-4)  # minute 20 again, moved
    out[62] = report(2, lat=40.0 + 2 * 0.0028)  # a repeat: accepted as a duplicate
    out[100] = report(33, mmsi=MMSI + 1, lon=181)
    return out


def test_slices_give_the_answer_of_one_pass(
    make_client: Callable[..., TestClient], store_kind: dict[str, Any]
) -> None:
    batch = mixed_batch()
    answers, tracks = [], []
    for k, slice_reports in enumerate((10_000, 7, 1)):
        kind = dict(store_kind)
        if "redis_key_prefix" in kind:
            kind["redis_key_prefix"] += f"-{k}"
        client = make_client(ingest_slice_reports=slice_reports, **kind)
        r = client.post("/v1/positions/batch", json={"reports": batch})
        assert r.status_code == 200, r.text
        answers.append(r.json())
        tracks.append([client.get(f"/v1/vessels/{MMSI + v}/track").json() for v in range(3)])
        if "redis_key_prefix" in kind:
            asyncio.run(delete_prefix(REDIS_URL, kind["redis_key_prefix"]))
    assert answers[0] == answers[1] == answers[2]
    assert tracks[0] == tracks[1] == tracks[2]
    rejected = {x["index"]: x["error"] for x in answers[0]["rejected"]}
    assert sorted(rejected) == [5, 17, 30, 44, 64, 100]
    assert "lat 91" in rejected[5] and "timestamp: Field required" in rejected[17]
    assert "valid dictionary" in rejected[30] and "position jump" in rejected[44]
    assert "conflicting report" in rejected[64] and "lon 181" in rejected[100]
    assert answers[0]["accepted"] == len(batch) - 6
    # Every valid report is in its vessel's window (one per 300 s slot: minutes 4, 9, ...).
    stored = [p["timestamp"] for p in tracks[0][1]["points"]]
    want = [report(m)["timestamp"] for m in (4, 9, 14, 19, 24, 29, 34, 39)]
    assert stored == want


class _FailingAfter(InProcessWindowStore):
    """An in-process store whose second ingest call finds the store gone."""

    calls = 0

    async def ingest(self, fixes: Sequence[Fix], *, now_s: float) -> list[IngestOutcome]:
        type(self).calls += 1
        if type(self).calls > 1:
            raise StoreUnavailableError("gone")
        return await super().ingest(fixes, now_s=now_s)


def test_an_outage_after_some_slices_says_what_was_applied(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(ingest_slice_reports=10, retry_after_s=3)
    store = _FailingAfter()
    client.app.dependency_overrides[get_store] = lambda: store  # type: ignore[attr-defined]
    r = client.post("/v1/positions/batch", json={"reports": [report(i) for i in range(25)]})
    assert r.status_code == 503 and r.headers["Retry-After"] == "3"
    assert "after 10 of 25 valid reports were applied" in r.json()["detail"]
    text = client.get("/metrics").text
    assert 'vts_reports_ingested_total{result="store_unavailable"} 15.0' in text


@pytest.mark.anyio
async def test_a_forecast_is_answered_between_the_slices_of_a_large_batch(
    tmp_path: Any, actor_path: Any
) -> None:
    settings = Settings(
        model_path=actor_path,
        redis_url=None,
        database_url=f"sqlite:///{tmp_path / 'v.sqlite3'}",
        ingest_slice_reports=100,
        log_level="WARNING",
    )
    app = create_app(settings)
    done: list[str] = []
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            r = await http.post("/v1/positions/batch", json={"reports": [report(0)]})
            assert r.json()["accepted"] == 1
            big = [report(i, mmsi=MMSI + 1 + i % 500) for i in range(5_000)]

            async def ingest() -> None:
                r = await http.post("/v1/positions/batch", json={"reports": big})
                assert r.json()["accepted"] == 5_000
                done.append("batch")

            async def forecast() -> None:
                await asyncio.sleep(0)  # the batch request is under way first
                for _ in range(3):
                    r = await http.get(f"/v1/vessels/{MMSI}/forecast")
                    assert r.status_code == 200
                done.append("forecasts")

            await asyncio.gather(ingest(), forecast())
    assert done == ["forecasts", "batch"]
