"""The live recalibration of radius90_km on SQLite and a real PostgreSQL: each verified point moves
the multiplier once however many replicas verify, by the adaptive-conformal step, within bounds."""

from __future__ import annotations

import math
import threading
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest

from service.core.uncertainty import RECALIBRATION_BOUNDS, recalibration_step
from service.db.migrate import open_database
from service.db.models import ModelRecord
from service.db.repository import ForecastRecord, insert_forecasts
from service.recalibration import LiveRecalibration
from service.verification import ForecastVerifier
from service.window_store import Track

EPOCH = datetime(2000, 1, 1, tzinfo=UTC)
#: Radii of the logged points: 1.5 km at every horizon, so points 1-2 fall inside, 3-4 outside.
RADIUS_KM = 1.5


def _model(url: str) -> int:
    db = open_database(url)
    with db.session() as session:
        record = ModelRecord(
            name="cnn-ppo",
            version="v",
            onnx_sha256="0" * 64,
            card={},
            metrics={},
            first_loaded_at=EPOCH,
            last_loaded_at=EPOCH,
        )
        session.add(record)
        session.flush()
        model_id = int(record.id)
    db.dispose()
    return model_id


def _track(mmsi: int) -> Track:
    """Due north at 0.015 deg an hour from EPOCH + 2 h on; the logged points go 0.01 deg an
    hour, so they err by 0.56, 1.11, 1.67, 2.22 km at 1-4 h (within 1.5 km at 1 and 2 h)."""
    t = np.arange(0.0, 8 * 3600 + 1, 300.0) + EPOCH.timestamp()
    hours = (t - EPOCH.timestamp()) / 3600.0
    n = t.size
    return Track(
        mmsi=mmsi,
        t_s=t,
        lat_deg=50.0 + 0.01 * np.maximum(hours - 2.0, 0.0) * 1.5,
        lon_deg=np.full(n, 1.0),
        sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def _log(url: str, count: int, model_id: int | None, method: str = "cnn-ppo") -> None:
    db = open_database(url)
    origin = EPOCH + timedelta(hours=2)
    records = [
        ForecastRecord(
            mmsi=200_000_000 + i % 5,
            origin_time=origin,
            origin_lat=50.0,
            origin_lon=1.0,
            points=tuple(
                {
                    "horizon_h": k,
                    "timestamp": (origin + timedelta(hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ"),
                    "lat": 50.0 + 0.01 * k,
                    "lon": 1.0,
                    "radius90_km": RADIUS_KM,
                }
                for k in range(1, 5)
            ),
            method=method,
            model_version="v",
            history_h=10.0,
            issued_at=datetime.now(UTC),
            model_id=model_id,
        )
        for i in range(count)
    ]
    with db.session() as session:
        insert_forecasts(session, records=records)
    db.dispose()


def _recalibration(url: str, model_id: int, **kw: Any) -> LiveRecalibration:
    recal = LiveRecalibration(
        open_database(url), model_id=model_id, calibrated_methods={"cnn-ppo"}, **kw
    )
    recal.prime()
    return recal


def test_the_step_is_zero_on_average_at_90_percent_coverage() -> None:
    assert recalibration_step(10, 100) == pytest.approx(0.0)
    assert recalibration_step(0, 10) == pytest.approx(-0.05)
    assert recalibration_step(1, 1) == pytest.approx(0.05 * 0.9)


def test_a_new_model_starts_at_one_and_the_off_switch_serves_the_sidecar(any_url: str) -> None:
    model_id = _model(any_url)
    recal = _recalibration(any_url, model_id)
    assert recal.enabled
    assert recal.multiplier() == pytest.approx(np.ones(4))
    assert recal.state()["by_horizon"]["1"] == {"multiplier": 1.0, "scored": 0, "missed": 0}
    off = _recalibration(any_url, model_id, gamma=0.0)
    assert not off.enabled and off.multiplier() is None
    assert not LiveRecalibration(
        open_database(any_url), model_id=None, calibrated_methods={"cnn-ppo"}
    ).enabled


def test_racing_verifiers_move_the_multiplier_once_per_point(any_url: str) -> None:
    """Four replicas score 300 forecasts at once: the multiplier moved by exactly what one
    scorer of every point would have moved it by (no step lost, none counted twice)."""
    model_id = _model(any_url)
    _log(any_url, 300, model_id)
    _log(any_url, 20, model_id, method="dead-reckoning")  # not calibrated: moves nothing
    tracks = {200_000_000 + i: _track(200_000_000 + i) for i in range(5)}
    verifiers = [
        ForecastVerifier(
            open_database(any_url),
            store=None,  # type: ignore[arg-type]
            settle_s=0.0,
            recalibration=_recalibration(any_url, model_id, gamma=0.001),
        )
        for _ in range(4)
    ]
    barrier = threading.Barrier(len(verifiers))
    errors: list[BaseException] = []

    def work(v: ForecastVerifier) -> None:
        try:
            barrier.wait()
            v.score_tracks(tracks)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(v,)) for v in verifiers]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    reader = _recalibration(any_url, model_id)
    state = reader.state()["by_horizon"]
    for k in range(1, 5):
        missed = 0 if k <= 2 else 300
        assert state[str(k)]["scored"] == 300
        assert state[str(k)]["missed"] == missed
        want = math.exp(recalibration_step(missed, 300, gamma=0.001))
        assert state[str(k)]["multiplier"] == pytest.approx(want, rel=1e-9)
    assert reader.multiplier() == pytest.approx([state[str(k)]["multiplier"] for k in range(1, 5)])
    for v in verifiers:
        assert v.recalibration is not None
        v.recalibration.refresh()
        assert v.recalibration.multiplier() == pytest.approx(reader.multiplier())
        v.database.dispose()


def test_the_multiplier_stays_within_its_bounds(any_url: str) -> None:
    model_id = _model(any_url)
    _log(any_url, 100, model_id)
    recal = _recalibration(any_url, model_id, gamma=1.0)
    verifier = ForecastVerifier(
        recal.database,
        store=None,  # type: ignore[arg-type]
        settle_s=0.0,
        recalibration=recal,
    )
    verifier.score_tracks({200_000_000 + i: _track(200_000_000 + i) for i in range(5)})
    recal.refresh()
    m = recal.multiplier()
    assert m is not None
    # 100 hits at 1-2 h: log m = -10 -> the lower bound; 100 misses at 3-4 h: the upper.
    assert m == pytest.approx([*[RECALIBRATION_BOUNDS[0]] * 2, *[RECALIBRATION_BOUNDS[1]] * 2])
