"""Live verification through the app: logged forecast points scored once against the later track,
``GET /v1/verification`` from SQL (surviving a restart) and the Prometheus series."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.core.ais import MAX_STEP_KM, VOYAGE_GAP_S
from service.core.geodesy import haversine_km
from service.core.kinematics import constant_velocity
from service.core.resample import hourly_history, interp_track
from service.verification import REFERENCE_METHOD, truths_at
from service.window_store import Track
from tests.service.test_api_forecasts import MMSI, T0, ingest, reports


def drain(client: TestClient) -> None:
    """Run the app's verifier until nothing is queued (its forecast log flushed first)."""
    verifier = client.app.state.operations.verifier  # type: ignore[attr-defined]
    client.portal.call(verifier.drain)  # type: ignore[union-attr]


def track_of(client: TestClient, mmsi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = client.get(f"/v1/vessels/{mmsi}/track").json()["points"]
    t = np.array([p["timestamp"] for p in points], dtype="datetime64[s]").astype(np.int64)
    return (
        t.astype(np.float64),
        np.array([p["lat"] for p in points]),
        np.array([p["lon"] for p in points]),
    )


def later(mmsi: int, start_min: int, end_min: int) -> list[dict[str, Any]]:
    """The reports of :func:`reports` after ``start_min`` up to ``end_min`` (every 2 min)."""
    return reports(mmsi, end_min)[start_min // 2 + 1 :]


def test_forecast_points_are_scored_once_against_the_later_track(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    url = f"sqlite:///{tmp_path / 'verify.sqlite3'}"
    client = make_client(database_url=url)
    since = datetime.now(UTC) - timedelta(seconds=5)
    ingest(client, reports(MMSI, 660))  # 11 h: the model
    forecast = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert forecast["method"] == "cnn-ppo"
    t, lat, lon = track_of(client, MMSI)
    hist = hourly_history(t, lat, lon, steps=1)
    ref_lat, ref_lon = constant_velocity(hist.lat_deg[None], hist.lon_deg[None], 4)
    ingest(client, later(MMSI, 660, 780))  # +2 h: points 1 and 2 have come true
    drain(client)
    ingest(client, later(MMSI, 780, 960))  # +5 h: all four
    drain(client)
    ingest(client, later(MMSI, 960, 1000))  # more reports score nothing twice
    drain(client)
    t, lat, lon = track_of(client, MMSI)
    interval = {"since": since.isoformat(), "until": (since + timedelta(hours=1)).isoformat()}
    answer = client.get("/v1/verification", params=interval).json()
    assert set(answer) == {"since", "until", "by_method", "radius_recalibration"}
    assert set(answer["by_method"]) == {"cnn-ppo", REFERENCE_METHOD}
    for k, p in enumerate(forecast["points"]):
        tp = T0 + 660 * 60 + 3600 * (k + 1)
        true_lat, true_lon = interp_track(t, lat, lon, [tp])
        want = float(haversine_km(p["lat"], p["lon"], true_lat[0], true_lon[0]))
        got = answer["by_method"]["cnn-ppo"][str(k + 1)]
        assert got["n"] == 1
        assert got["rmse_km"] == pytest.approx(want, abs=1e-9)
        assert got["mae_km"] == pytest.approx(want, abs=1e-9)
        assert got["coverage90"] == (1.0 if want <= p["radius90_km"] else 0.0)
        ref = answer["by_method"][REFERENCE_METHOD][str(k + 1)]
        want_ref = float(haversine_km(ref_lat[0, k], ref_lon[0, k], true_lat[0], true_lon[0]))
        assert ref["n"] == 1 and ref["coverage90"] is None
        assert ref["rmse_km"] == pytest.approx(want_ref, abs=1e-9)
    metrics = client.get("/metrics").text
    assert 'vts_forecast_error_km_count{horizon_h="4",method="cnn-ppo"} 1.0' in metrics
    assert (
        f'vts_forecast_error_km_count{{horizon_h="1",method="{REFERENCE_METHOD}"}} 1.0' in metrics
    )
    assert 'vts_forecast_scored_total{horizon_h="2",method="cnn-ppo"} 1.0' in metrics
    assert 'vts_forecast_within_radius_total{horizon_h="1",method="cnn-ppo"} 1.0' in metrics
    series = [line for line in metrics.splitlines() if line.startswith("vts_forecast_")]
    assert series and not any("mmsi" in line for line in series)
    # An interval that holds no issue time answers no methods.
    empty = client.get(
        "/v1/verification",
        params={"since": "2020-01-01T00:00:00Z", "until": since.strftime("%Y-%m-%dT%H:%M:%SZ")},
    ).json()
    assert empty["by_method"] == {}
    # A restart (new process state, same database) answers the same.
    client.__exit__(None, None, None)
    again = make_client(database_url=url)
    assert again.get("/v1/verification", params=interval).json() == answer


def test_a_point_not_yet_reached_waits_and_a_gap_is_passed_over(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    since = datetime.now(UTC) - timedelta(seconds=5)
    ingest(client, reports(MMSI, 90))  # constant velocity
    assert client.get(f"/v1/vessels/{MMSI}/forecast").json()["method"] == "constant-velocity"
    ingest(client, later(MMSI, 90, 140))  # under 1 h later: nothing due
    drain(client)
    answer = client.get("/v1/verification", params={"since": since.isoformat()}).json()
    assert answer["by_method"] == {}
    ingest(client, later(MMSI, 140, 160))
    drain(client)
    got = client.get("/v1/verification", params={"since": since.isoformat()}).json()["by_method"]
    assert {m: sorted(v) for m, v in got.items()} == {
        "constant-velocity": ["1"],
        REFERENCE_METHOD: ["1"],
    }
    # The served constant velocity and the reference are the same forecast.
    assert got["constant-velocity"]["1"]["rmse_km"] == pytest.approx(
        got[REFERENCE_METHOD]["1"]["rmse_km"], abs=1e-9
    )


def test_verification_needs_the_read_scope() -> None:
    from service.auth import required_scope

    assert required_scope("GET", "/v1/verification", metrics_require_key=False) == "read"


def test_interval_zero_turns_verification_off(make_client: Callable[..., TestClient]) -> None:
    client = make_client(verification_interval_s=0)
    since = datetime.now(UTC) - timedelta(seconds=5)
    ingest(client, reports(MMSI, 90))
    assert client.get(f"/v1/vessels/{MMSI}/forecast").status_code == 200
    ingest(client, later(MMSI, 90, 200))
    drain(client)
    answer = client.get("/v1/verification", params={"since": since.isoformat()}).json()
    assert answer["by_method"] == {}


def test_verified_points_recalibrate_the_radii_of_later_forecasts(
    make_client: Callable[..., TestClient], serving_model_path: Path, tmp_path: Path
) -> None:
    """Once 50 points of a horizon have come true, new forecasts are served with the sidecar's
    radius times the conformal quantile of error / radius over them; window 0 turns it off.
    The shipped model (its sidecar calibrates the radii); 55 vessels on the same track."""
    fleet = [MMSI + i for i in range(55)]
    url = f"sqlite:///{tmp_path / 'recalibrate.sqlite3'}"
    client = make_client(model_path=serving_model_path, database_url=url)
    off = make_client(model_path=serving_model_path, radius_recalibration_window=0)
    since = datetime.now(UTC) - timedelta(seconds=5)
    first = []
    for c in (client, off):
        ingest(c, [r for m in fleet[:30] for r in reports(m, 660)])
        ingest(c, [r for m in fleet[30:] for r in reports(m, 660)])
        body = c.post("/v1/forecasts", json={"mmsis": fleet, "horizon_h": 4}).json()
        first.append(body["forecasts"][0])
    assert first[0] == first[1]  # nothing verified yet: the sidecar's radii on both
    t, lat, lon = track_of(client, MMSI)
    for c in (client, off):
        ingest(c, [r for m in fleet for r in later(m, 660, 960)])
        drain(c)
    t, lat, lon = track_of(client, MMSI)
    state = client.get("/v1/verification", params={"since": since.isoformat()}).json()
    recal = state["radius_recalibration"]
    assert recal["enabled"] and recal["window"] == 1000
    multiplier = []
    for k, p in enumerate(first[0]["points"]):
        true_lat, true_lon = interp_track(t, lat, lon, [T0 + 660 * 60 + 3600 * (k + 1)])
        ratio = float(haversine_km(p["lat"], p["lon"], true_lat[0], true_lon[0])) / p["radius90_km"]
        row = recal["by_horizon"][str(k + 1)]
        assert row["points"] == len(fleet)
        assert row["multiplier"] == pytest.approx(min(max(ratio, 0.25), 5.0), rel=1e-9)
        assert row["sidecar_coverage"] == (1.0 if ratio <= 1.0 else 0.0)
        multiplier.append(row["multiplier"])
    metrics = client.get("/metrics").text
    assert f'vts_radius_multiplier{{horizon_h="1"}} {multiplier[0]!r}' in metrics
    assert off.get("/v1/verification", params={"since": since.isoformat()}).json()[
        "radius_recalibration"
    ] == {"enabled": False, "window": 0, "by_horizon": {}}
    # The windows have changed: both compute anew, one with the multipliers, one without.
    again, base = (c.get(f"/v1/vessels/{MMSI}/forecast").json() for c in (client, off))
    assert again["origin"] == base["origin"]
    sidecar = np.array([p["radius90_km"] for p in base["points"]])
    bound = MAX_STEP_KM * np.arange(1, 5) + haversine_km(
        base["origin"]["lat"],
        base["origin"]["lon"],
        np.array([p["lat"] for p in base["points"]]),
        np.array([p["lon"] for p in base["points"]]),
    )
    want = np.maximum.accumulate(np.minimum(sidecar * np.array(multiplier), bound))
    assert [p["radius90_km"] for p in again["points"]] == pytest.approx(want.tolist(), rel=1e-9)
    # A restart keeps the multipliers (they live in the database).
    client.__exit__(None, None, None)
    again_client = make_client(model_path=serving_model_path, database_url=url)
    restarted = again_client.get("/v1/verification", params={"since": since.isoformat()}).json()
    assert restarted["radius_recalibration"] == recal


def truth_at(track: Track, t_s: float) -> tuple[float, float] | None:
    """The rule, one time at a time (the verifier's before it scored in arrays): the stored
    track at ``t_s`` by :func:`interp_track` between the fixes around it, None outside the
    window or inside a gap over 1 h."""
    t = track.t_s
    if t_s < t[0] or t_s > t[-1]:
        return None
    i = int(np.searchsorted(t, t_s, side="left"))
    if t[i] == t_s:
        return float(track.lat_deg[i]), float(track.lon_deg[i])
    if t[i] - t[i - 1] > VOYAGE_GAP_S:
        return None
    lat, lon = interp_track(
        t[i - 1 : i + 1], track.lat_deg[i - 1 : i + 1], track.lon_deg[i - 1 : i + 1], [t_s]
    )
    return float(lat[0]), float(lon[0])


def test_truths_at_is_the_scalar_rule_for_every_time_at_once() -> None:
    """The verifier's vectorised truth (one call per forecast) against the scalar rule: exact
    fixes, interpolation, the antimeridian, gaps over 1 h, times outside the window."""
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.choice([60.0, 300.0, 900.0, 4000.0], size=60, p=[0.4, 0.4, 0.15, 0.05]))
    n = t.size
    track = Track(
        mmsi=1,
        t_s=t,
        lat_deg=50.0 + np.cumsum(rng.normal(0.0, 0.01, n)),
        lon_deg=(179.9 + np.cumsum(rng.normal(0.0, 0.02, n)) + 180.0) % 360.0 - 180.0,
        sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )
    tq = np.concatenate([t[::3], rng.uniform(t[0] - 500.0, t[-1] + 500.0, 400)])
    lat, lon, ok = truths_at(track, tq)
    for j, q in enumerate(tq):
        want = truth_at(track, float(q))
        assert ok[j] == (want is not None), q
        if want is not None:
            assert lat[j] == pytest.approx(want[0], abs=1e-9)
            assert abs(((lon[j] - want[1]) + 180.0) % 360.0 - 180.0) < 1e-9
        else:
            assert np.isnan(lat[j]) and np.isnan(lon[j])


def test_times_outside_years_1_to_9999_in_utc_are_a_clear_422(
    make_client: Callable[..., TestClient],
) -> None:
    """Valid RFC 3339 that no database can hold once in UTC (found by the schema fuzz): a 422
    naming the parameter, not a 503 'database unavailable'; year 1 itself is answered, padded."""
    client = make_client()
    for path in ("/v1/verification", f"/v1/vessels/{MMSI}/forecasts"):
        for name, value in (
            ("since", "0001-01-01T00:00:00+01:00"),
            ("until", "9999-12-31T23:59:59-01:00"),
        ):
            params = {"since": "2020-01-01T00:00:00Z", name: value}
            response = client.get(path, params=params)
            assert response.status_code == 422, (path, name, response.text)
            assert name in response.json()["detail"] and "1-9999" in response.json()["detail"]
        ok = client.get(path, params={"since": "0001-01-01T00:00:00Z"})
        assert ok.status_code == 200 and ok.json()["since"] == "0001-01-01T00:00:00Z"
