"""Ingest through the ASGI app: every bad input gets a clear error and nothing valid is lost."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.report_validation import format_timestamp

MMSI = 367_000_001
T0 = 1_593_475_200  # 2020-06-30T00:00:00Z


def report(i: int = 0, *, mmsi: int = MMSI, **fields: Any) -> dict[str, Any]:
    """A valid report: a vessel heading north at about 10 kn, one report a minute."""
    base: dict[str, Any] = {
        "mmsi": mmsi,
        "timestamp": format_timestamp(T0 + 60 * i),
        "lat": 40.0 + i * 0.0028,
        "lon": -73.0,
        "sog": 10.0,
        "cog": 0.0,
        "heading": 1,
        "vessel_type": 70,
        "nav_status": 0,
    }
    base.update(fields)
    return base


def track_points(client: TestClient, mmsi: int = MMSI) -> list[dict[str, Any]]:
    r = client.get(f"/v1/vessels/{mmsi}/track")
    assert r.status_code == 200, r.text
    points: list[dict[str, Any]] = r.json()["points"]
    return points


def test_one_report_is_accepted(client: TestClient) -> None:
    r = client.post("/v1/positions", json=report())
    assert r.status_code == 202
    assert r.json() == {"mmsi": MMSI, "accepted": True, "result": "stored"}
    (point,) = track_points(client)
    assert point == {
        "timestamp": "2020-06-30T00:00:00Z",
        "lat": 40.0,
        "lon": -73.0,
        "sog": 10.0,
        "cog": 0.0,
        "heading": 1,
    }


def test_not_available_codes_are_stored_as_absent(client: TestClient) -> None:
    r = client.post("/v1/positions", json=report(sog=102.3, cog=360, heading=511))
    assert r.status_code == 202, r.text
    (point,) = track_points(client)
    assert point["sog"] is None and point["cog"] is None and point["heading"] is None


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"lat": 91}, "lat 91 means 'position not available'"),
        ({"lon": 181}, "lon 181 means 'position not available'"),
        ({"lat": -90.5}, "lat must be within [-90, 90]"),
        ({"lon": 180.01}, "lon must be within [-180, 180]"),
        ({"sog": 31.0}, "above the 30 kn cleaning limit"),
        ({"sog": -1.0}, "sog must not be negative"),
        ({"cog": 361.0}, "cog must be within [0, 360)"),
        ({"heading": 360}, "heading must be a whole degree"),
        ({"nav_status": 16}, "nav_status must be within [0, 15]"),
        ({"vessel_type": -1}, "vessel_type must be within"),
        ({"mmsi": 12345}, "mmsi must have nine digits"),
        ({"timestamp": "2020-06-30T00:00:00"}, "timestamp must carry a UTC offset"),
        ({"timestamp": "2099-01-01T00:00:00Z"}, "ahead of the server clock"),
    ],
)
def test_bad_values_are_rejected_with_the_reason(
    client: TestClient, fields: dict[str, Any], reason: str
) -> None:
    r = client.post("/v1/positions", json=report(**fields))
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"]
    assert client.get(f"/v1/vessels/{MMSI}/track").status_code == 404


def test_slightly_future_timestamps_are_accepted_far_future_not(client: TestClient) -> None:
    soon = format_timestamp(time.time() + 60)
    assert client.post("/v1/positions", json=report(timestamp=soon)).status_code == 202
    later = format_timestamp(time.time() + 3600)
    r = client.post("/v1/positions", json=report(mmsi=MMSI + 1, timestamp=later))
    assert r.status_code == 422 and "ahead of the server clock" in r.json()["detail"]


@pytest.mark.parametrize("missing", ["mmsi", "timestamp", "lat", "lon"])
def test_missing_required_fields_are_named(client: TestClient, missing: str) -> None:
    body = report()
    del body[missing]
    r = client.post("/v1/positions", json=body)
    assert r.status_code == 422
    assert any(err["loc"][-1] == missing for err in r.json()["detail"])


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_rejected(client: TestClient, value: str) -> None:
    body = json.dumps(report()).replace('"lat": 40.0', f'"lat": {value}')
    assert value in body
    r = client.post("/v1/positions", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert "finite" in json.dumps(r.json())


def test_wrong_types_are_rejected(client: TestClient) -> None:
    r = client.post("/v1/positions", json=report(lat="north"))
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "lat"]


def test_malformed_json_is_rejected(client: TestClient) -> None:
    headers = {"content-type": "application/json"}
    r = client.post("/v1/positions", content=b'{"mmsi": 1,', headers=headers)
    assert r.status_code == 422
    r = client.post("/v1/positions/batch", content=b'{"reports": [', headers=headers)
    assert r.status_code == 422 and "malformed JSON" in r.json()["detail"]
    r = client.post("/v1/positions/batch", json=[report()])
    assert r.status_code == 422 and '{"reports": [...]}' in r.json()["detail"]


def test_a_batch_stores_every_valid_report_and_explains_the_rest(client: TestClient) -> None:
    reports: list[Any] = [report(i) for i in range(12)]
    reports[2] = report(2, lat=91)
    reports[4] = {"mmsi": MMSI, "lat": 40.0}  # no timestamp, no lon
    reports[5] = "not an object"
    reports[7] = report(7, lat=45.0)  # a jump: 500 km in a minute
    reports[9] = report(3)  # a repeat of report 3: accepted, already covered
    reports.append(report(0, mmsi=MMSI + 1, lon=181))
    r = client.post("/v1/positions/batch", json={"reports": reports})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["accepted"] == 8
    rejected = {x["index"]: x["error"] for x in body["rejected"]}
    assert sorted(rejected) == [2, 4, 5, 7, 12]
    assert "lat 91" in rejected[2]
    assert "timestamp: Field required" in rejected[4] and "lon: Field required" in rejected[4]
    assert "valid dictionary" in rejected[5]
    assert "position jump" in rejected[7]
    assert "lon 181" in rejected[12]
    stored = [p["timestamp"] for p in track_points(client)]
    # Slots of 300 s keep the latest valid fix of each: minutes 0-4 -> 3, 5-9 -> 8, 10-14 -> 11.
    assert stored == [format_timestamp(T0 + 60 * m) for m in (3, 8, 11)]


def test_batch_over_the_limit_is_413(make_client: Callable[..., TestClient]) -> None:
    client = make_client(max_batch_reports=10)
    r = client.post("/v1/positions/batch", json={"reports": [report(i) for i in range(11)]})
    assert r.status_code == 413 and "at most 10 reports" in r.json()["detail"]
    assert client.post("/v1/positions/batch", json={"reports": [report()]}).status_code == 200


def test_the_default_batch_limit_is_10000(client: TestClient) -> None:
    reports = [report(0)] * 10_001
    r = client.post("/v1/positions/batch", json={"reports": reports})
    assert r.status_code == 413 and "at most 10000 reports" in r.json()["detail"]


def test_oversized_bodies_are_413(make_client: Callable[..., TestClient]) -> None:
    client = make_client(max_body_bytes=2_000)
    big = {"reports": [report(i) for i in range(40)]}
    r = client.post("/v1/positions/batch", json=big)
    assert r.status_code == 413 and "2000 bytes" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:  # streamed without a Content-Length
        data = json.dumps(big).encode()
        for i in range(0, len(data), 500):
            yield data[i : i + 500]

    r = client.post(
        "/v1/positions/batch", content=chunks(), headers={"content-type": "application/json"}
    )
    assert r.status_code == 413
    assert client.get(f"/v1/vessels/{MMSI}/track").status_code == 404
    assert client.post("/v1/positions", json=report()).status_code == 202


def test_offsets_other_than_utc_are_converted(client: TestClient) -> None:
    r = client.post("/v1/positions", json=report(1, timestamp="2020-06-30T02:01:00+02:00"))
    assert r.status_code == 202
    assert [p["timestamp"] for p in track_points(client)] == ["2020-06-30T00:01:00Z"]


def test_ingest_counts_by_result(client: TestClient) -> None:
    client.post("/v1/positions/batch", json={"reports": [report(0), report(0), report(1, lat=91)]})
    text = client.get("/metrics").text
    assert 'vts_reports_ingested_total{result="stored"} 1.0' in text
    assert 'vts_reports_ingested_total{result="duplicate"} 1.0' in text
    assert 'vts_reports_ingested_total{result="invalid"} 1.0' in text
    assert "vts_vessels_tracked 1.0" in text
    assert "vts_event_loop_lag_seconds_count" in text
    assert str(MMSI) not in text


def test_request_logs_are_structured_and_carry_no_payload(client: TestClient) -> None:
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Keep()
    logger = logging.getLogger("vts.request")
    logger.addHandler(handler)
    try:
        client.post("/v1/positions", json=report(lat=40.123456))
        client.get(f"/v1/vessels/{MMSI}/forecast?horizon_h=9")
    finally:
        logger.removeHandler(handler)
    lines = [json.loads(r.getMessage()) for r in records]
    assert [(x["method"], x["route"], x["status"]) for x in lines] == [
        ("POST", "/v1/positions", 202),
        ("GET", "/v1/vessels/{mmsi}/forecast", 422),
    ]
    assert all(set(x) == {"event", "method", "route", "status", "duration_ms"} for x in lines)
    assert all(x["duration_ms"] > 0 for x in lines)
    text = " ".join(r.getMessage() for r in records)
    assert "40.123456" not in text and str(MMSI) not in text
