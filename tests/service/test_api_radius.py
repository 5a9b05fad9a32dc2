"""``radius90_km`` on every forecast point: single and batch, the model and every fallback."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from service.core.ais import MAX_STEP_KM
from service.core.geodesy import haversine_km
from service.core.model_card import ModelCard, sidecar_path
from tests.service.test_api_forecasts import MMSI, ingest, reports

VESSELS = {
    MMSI: ({}, 660, "cnn-ppo"),  # 11 h: the model
    MMSI + 1: ({}, 90, "constant-velocity"),
    MMSI + 2: ({"sog": 12.0, "cog": 30.0}, 20, "dead-reckoning"),
    MMSI + 3: ({}, 20, "stay-put"),
}


def _forecasts(client: TestClient) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    for mmsi, (fields, minutes, _) in VESSELS.items():
        ingest(client, reports(mmsi, minutes, **fields))
    single = [client.get(f"/v1/vessels/{m}/forecast").json() for m in VESSELS]
    batch = client.post("/v1/forecasts", json={"mmsis": list(VESSELS), "horizon_h": 4}).json()
    assert {f["mmsi"]: f["method"] for f in single} == {m: v[2] for m, v in VESSELS.items()}
    return single, batch["forecasts"]


def _radii(forecast: dict[str, Any]) -> np.ndarray:
    return np.array([p["radius90_km"] for p in forecast["points"]])


def test_without_a_table_every_point_gets_the_conservative_30_kn_bound(client: TestClient) -> None:
    single, batch = _forecasts(client)
    for f in single + batch:
        o = f["origin"]
        lat = np.array([p["lat"] for p in f["points"]])
        lon = np.array([p["lon"] for p in f["points"]])
        want = MAX_STEP_KM * np.arange(1, 5) + haversine_km(o["lat"], o["lon"], lat, lon)
        np.testing.assert_allclose(_radii(f), want, rtol=1e-12)
    assert single == batch


def test_a_calibrated_sidecar_gives_its_radii_single_and_batch(
    make_client: Callable[..., TestClient], serving_model_path: Path, tmp_path: Path
) -> None:
    card = ModelCard.load(sidecar_path(serving_model_path))
    if card.calibration is None:
        from tests.training.cnn_ppo_data import build_dataset
        from training.data.dataset import make_windows
        from training.evaluation.calibration import calibrate

        card.calibration = calibrate(None, make_windows(build_dataset(tmp_path).points))
    model = tmp_path / "model" / serving_model_path.name
    model.parent.mkdir()
    model.write_bytes(serving_model_path.read_bytes())
    card.save(sidecar_path(model))
    single, batch = _forecasts(make_client(model_path=model))
    assert single == batch
    table = card.calibration
    for f in single:
        r = _radii(f)
        assert r.shape == (4,) and np.all(np.isfinite(r)) and np.all(r > 0)
        assert np.all(np.diff(r) >= 0), "the radius must not shrink with the horizon"
        o = f["origin"]
        lat = np.array([p["lat"] for p in f["points"]])
        lon = np.array([p["lon"] for p in f["points"]])
        bound = MAX_STEP_KM * np.arange(1, 5) + haversine_km(o["lat"], o["lon"], lat, lon)
        if f["method"] in table.methods:
            # Calibrated: every radius is one of the table's values, far inside the bound.
            values = {round(x, 9) for m in [table.methods[f["method"]]] for x in m.radius90_km}
            for row in table.methods[f["method"]].by_speed + [
                c for cells in table.methods[f["method"]].by_cell for c in cells
            ]:
                values |= {round(x, 9) for x in row or []}
            assert {round(x, 9) for x in r} <= values
            assert np.all(r < bound)
        else:  # dead reckoning: not calibrated on positions-only data
            np.testing.assert_allclose(r, bound, rtol=1e-12)
