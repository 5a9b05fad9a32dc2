"""Forecasts through the ASGI app: the model path, the named fallbacks, horizons, batching."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.deps import get_predictor
from service.api.schemas import ForecastBatch, ForecastOut
from service.core.kinematics import constant_velocity, dead_reckoning, stay_put
from service.core.resample import hourly_history
from service.core.rollout import rollout
from service.predictor import OnnxPolicy
from service.report_validation import format_timestamp

MMSI = 367_000_001
T0 = 1_593_475_200  # 2020-06-30T00:00:00Z


def reports(mmsi: int, minutes: int, *, every_min: int = 2, **fields: Any) -> list[dict[str, Any]]:
    """A vessel curving gently at about 8 kn for ``minutes`` minutes."""
    out = []
    for m in range(0, minutes + 1, every_min):
        out.append(
            {
                "mmsi": mmsi,
                "timestamp": format_timestamp(T0 + 60 * m),
                "lat": 40.0 + 0.0022 * m,
                "lon": -73.0 + 0.0015 * m + 1e-6 * m * m,
                **fields,
            }
        )
    return out


def ingest(client: TestClient, batch: list[dict[str, Any]]) -> None:
    r = client.post("/v1/positions/batch", json={"reports": batch})
    assert r.status_code == 200 and not r.json()["rejected"], r.text


def stored_history(client: TestClient, mmsi: int, steps: int = 10):
    points = client.get(f"/v1/vessels/{mmsi}/track").json()["points"]
    t = np.array([p["timestamp"] for p in points], dtype="datetime64[s]").astype(np.int64)
    lat = np.array([p["lat"] for p in points])
    lon = np.array([p["lon"] for p in points])
    return hourly_history(t, lat, lon, steps=steps)


def test_unknown_vessel_is_404(client: TestClient) -> None:
    r = client.get(f"/v1/vessels/{MMSI}/forecast")
    assert r.status_code == 404 and str(MMSI) in r.json()["detail"]
    assert client.get(f"/v1/vessels/{MMSI}/track").status_code == 404
    assert client.get("/v1/vessels/12/forecast").status_code == 422


@pytest.mark.parametrize("horizon", ["0", "5", "-1", "two", "1.5"])
def test_bad_horizons_are_422(client: TestClient, horizon: str) -> None:
    ingest(client, reports(MMSI, 10))
    r = client.get(f"/v1/vessels/{MMSI}/forecast", params={"horizon_h": horizon})
    assert r.status_code == 422
    r = client.post("/v1/forecasts", json={"mmsis": [MMSI], "horizon_h": horizon})
    assert r.status_code == 422


def test_model_forecast_equals_the_rollout_of_the_stored_history(
    client: TestClient, actor_path: Path
) -> None:
    ingest(client, reports(MMSI, 11 * 60))
    r = client.get(f"/v1/vessels/{MMSI}/forecast")
    assert r.status_code == 200, r.text
    body = r.json()
    assert ForecastOut.model_validate(body).method == "cnn-ppo"
    assert body["method"] == "cnn-ppo" and body["model_version"] == "test-actor-1"
    assert body["history_h"] == 10
    assert body["origin"] == {
        "timestamp": format_timestamp(T0 + 660 * 60),
        "lat": pytest.approx(40.0 + 0.0022 * 660, abs=1e-7),
        "lon": pytest.approx(-73.0 + 0.0015 * 660 + 1e-6 * 660**2, abs=1e-7),
    }
    assert [p["timestamp"] for p in body["points"]] == [
        format_timestamp(T0 + 660 * 60 + k * 3600) for k in (1, 2, 3, 4)
    ]
    policy = OnnxPolicy(actor_path)
    hist = stored_history(client, MMSI)
    lat, lon = rollout(hist.lat_deg, hist.lon_deg, policy, policy.feature_config, 4)
    np.testing.assert_allclose([p["lat"] for p in body["points"]], lat[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose([p["lon"] for p in body["points"]], lon[0], rtol=0, atol=1e-9)
    short = client.get(f"/v1/vessels/{MMSI}/forecast", params={"horizon_h": 2}).json()
    assert [p["lat"] for p in short["points"]] == [p["lat"] for p in body["points"][:2]]


def test_fallbacks_are_named(client: TestClient) -> None:
    cv, dr, sp = MMSI, MMSI + 1, MMSI + 2
    ingest(client, reports(cv, 90))  # 1.5 h: constant velocity from the last hour
    ingest(client, reports(dr, 20, sog=12.0, cog=30.0))  # 20 min with SOG/COG: dead reckoning
    ingest(client, reports(sp, 20))  # 20 min, no SOG/COG: stay put
    got = {m: client.get(f"/v1/vessels/{m}/forecast").json() for m in (cv, dr, sp)}
    assert {m: f["method"] for m, f in got.items()} == {
        cv: "constant-velocity",
        dr: "dead-reckoning",
        sp: "stay-put",
    }
    assert all(f["model_version"] is None for f in got.values())
    assert got[cv]["history_h"] == 1 and got[dr]["history_h"] == 0

    def latlon(f: dict[str, Any]) -> tuple[list[float], list[float]]:
        return [p["lat"] for p in f["points"]], [p["lon"] for p in f["points"]]

    hist = stored_history(client, cv)
    want = constant_velocity(hist.lat_deg[None, -2:], hist.lon_deg[None, -2:], 4)
    np.testing.assert_allclose(latlon(got[cv]), [want[0][0], want[1][0]], atol=1e-9)
    o = got[dr]["origin"]
    want = dead_reckoning(o["lat"], o["lon"], 12.0, 30.0, 4)
    np.testing.assert_allclose(latlon(got[dr]), [want[0][0], want[1][0]], atol=1e-9)
    o = got[sp]["origin"]
    want = stay_put(o["lat"], o["lon"], 4)
    np.testing.assert_allclose(latlon(got[sp]), [want[0][0], want[1][0]], atol=0)
    # Moving 8 kn north-east: dead reckoning at 12 kn on 30 deg lands ~22 km away after 1 h.
    assert abs(got[dr]["points"][0]["lat"] - o["lat"]) > 0.15


def test_new_shuttle_falls_back_to_stay_put(client: TestClient) -> None:
    """Under the model's 10 h, a vessel whose own last hours say constant velocity has been wrong
    (11 km out in one hour, back in the next) is held where it is, and is named so."""
    out = []
    for m in range(0, 181, 2):
        north_km = 11.0 * (1.0 - abs((m % 120) - 60) / 60.0)  # 0 at even hours, 11 km at odd
        out.append(
            {
                "mmsi": MMSI,
                "timestamp": format_timestamp(T0 + 60 * m),
                "lat": 40.0 + north_km / 111.2,
                "lon": -73.0,
            }
        )
    ingest(client, out)
    got = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert got["method"] == "stay-put" and got["history_h"] == 3, got["history_h"]
    o = got["origin"]
    assert all(p["lat"] == o["lat"] and p["lon"] == o["lon"] for p in got["points"])
    batch = client.post("/v1/forecasts", json={"mmsis": [MMSI], "horizon_h": 4}).json()
    assert batch["forecasts"][0]["method"] == "stay-put"


def test_batch_forecasts_use_one_onnx_call_per_step(client: TestClient, actor_path: Path) -> None:
    policy = OnnxPolicy(actor_path)
    calls: list[int] = []

    def counting(maps: np.ndarray) -> np.ndarray:
        calls.append(maps.shape[0])
        return policy(maps)

    class Counting:
        feature_config = policy.feature_config
        version = policy.version

        def __call__(self, maps: np.ndarray) -> np.ndarray:
            return counting(maps)

    client.app.dependency_overrides[get_predictor] = Counting  # type: ignore[attr-defined]
    vessels = [MMSI + k for k in range(40)]
    for k, m in enumerate(vessels):
        ingest(client, reports(m, 11 * 60 if k % 4 else 30, every_min=6))
    r = client.post("/v1/forecasts", json={"mmsis": [*vessels, 999_999_999], "horizon_h": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert ForecastBatch.model_validate(body).missing == [999_999_999]
    assert [f["mmsi"] for f in body["forecasts"]] == vessels
    methods = [f["method"] for f in body["forecasts"]]
    assert methods.count("cnn-ppo") == 30 and methods.count("stay-put") == 10
    assert calls == [30, 30, 30]  # one call per step for all 30 model vessels
    single = client.get(f"/v1/vessels/{vessels[1]}/forecast", params={"horizon_h": 3}).json()
    assert single["points"] == body["forecasts"][1]["points"]


def test_missing_model_serves_fallbacks_and_is_not_ready(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    client = make_client(model_path=tmp_path / "absent.onnx")
    assert client.get("/healthz").status_code == 200
    r = client.get("/readyz")
    assert r.status_code == 503 and "Retry-After" in r.headers
    body = r.json()
    assert body["ready"] is False
    assert body["checks"]["store"] is True and body["checks"]["model"] is False
    assert "model file not found" in body["model_error"]
    ingest(client, reports(MMSI, 11 * 60))
    f = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert f["method"] == "constant-velocity" and f["history_h"] == 10
    assert "vts_model_loaded 0.0" in client.get("/metrics").text


def test_ready_with_the_model(client: TestClient) -> None:
    r = client.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert body["ready"] is True and body["model_version"] == "test-actor-1"
    assert body["checks"]["store"] is True and body["checks"]["model"] is True
    assert body["model_error"] is None


def test_forecast_metrics_and_openapi(client: TestClient) -> None:
    ingest(client, reports(MMSI, 11 * 60, every_min=10))
    client.get(f"/v1/vessels/{MMSI}/forecast")
    client.post("/v1/forecasts", json={"mmsis": [MMSI]})
    text = client.get("/metrics").text
    assert 'vts_forecasts_total{method="cnn-ppo"} 2.0' in text
    assert 'vts_forecast_duration_seconds_count{kind="single"} 1.0' in text
    # The batch asks again with nothing changed: answered from the cache, no second rollout.
    assert "vts_inference_duration_seconds_count 4.0" in text
    assert "vts_forecast_cache_hits_total 1.0" in text
    assert "vts_forecast_cache_misses_total 1.0" in text
    assert 'route="/v1/vessels/{mmsi}/forecast"' in text and str(MMSI) not in text
    spec = client.get("/openapi.json").json()
    assert {"/v1/positions", "/v1/positions/batch", "/v1/forecasts", "/readyz"} <= set(
        spec["paths"]
    )
    batch_schema = spec["paths"]["/v1/positions/batch"]["post"]["requestBody"]["content"]
    assert batch_schema["application/json"]["schema"]["properties"]["reports"]["maxItems"] == 10_000


def test_forecast_sink_receives_served_forecasts(client: TestClient) -> None:
    got: list[Any] = []

    class Sink:
        def submit(self, forecasts: Any) -> None:
            got.extend(forecasts)

    client.app.state.resources.forecast_sink = Sink()  # type: ignore[attr-defined]
    ingest(client, reports(MMSI, 30))
    client.get(f"/v1/vessels/{MMSI}/forecast")
    client.post("/v1/forecasts", json={"mmsis": [MMSI, MMSI + 5], "horizon_h": 2})
    client.get(f"/v1/vessels/{MMSI}/forecast")  # nothing changed: cached, nothing new issued
    assert [f["mmsi"] for f in got] == [MMSI, MMSI]
    assert got[0]["method"] == "stay-put"
    assert ForecastOut.model_validate(got[1]).origin.timestamp == format_timestamp(T0 + 30 * 60)
