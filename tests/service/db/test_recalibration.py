"""The live recalibration of radius90_km on SQLite and a real PostgreSQL: the multiplier is the
conformal quantile of error / sidecar radius over the most recent verified points, whatever
multiplier a forecast was served with, however many replicas verify."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest

from service.core.geodesy import haversine_km
from service.core.uncertainty import (
    RECALIBRATION_BOUNDS,
    recalibration_multiplier,
    served_multipliers,
)
from service.db.migrate import open_database
from service.db.models import ModelRecord
from service.db.repository import ForecastRecord, insert_forecasts
from service.recalibration import LiveRecalibration
from service.verification import ForecastVerifier
from service.window_store import Track
from tests.service.db.test_verification_race import race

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


def _track(mmsi: int, end_h: float = 8.0) -> Track:
    """Due north at 0.015 deg an hour from EPOCH + 2 h on, until EPOCH + ``end_h``; the logged
    points go 0.01 deg an hour, so they err by 0.56, 1.11, 1.67, 2.22 km at 1-4 h (within 1.5
    km at 1 and 2 h)."""
    t = np.arange(0.0, end_h * 3600 + 1, 300.0) + EPOCH.timestamp()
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


def _log(
    url: str,
    count: int,
    model_id: int | None,
    method: str = "cnn-ppo",
    *,
    multiplier: float | None = None,
    served_km: float | None = None,
) -> None:
    """``count`` forecasts of 5 vessels from EPOCH + 2 h, served with the radius ``served_km``
    (default: ``multiplier`` times RADIUS_KM) and logged as scaled by ``multiplier`` (None:
    unscaled, nothing logged)."""
    served = served_km if served_km is not None else RADIUS_KM * (multiplier or 1.0)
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
                    "radius90_km": served,
                }
                for k in range(1, 5)
            ),
            method=method,
            model_version="v",
            history_h=10.0,
            issued_at=datetime.now(UTC),
            model_id=model_id,
            radius_multiplier=None if multiplier is None else (multiplier,) * 4,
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
    recal.refresh()
    return recal


def _error_km(k: int) -> float:
    """What a logged point at horizon k errs by against :func:`_track`."""
    return float(haversine_km(50.0 + 0.01 * k, 1.0, 50.0 + 0.015 * k, 1.0))


def test_the_multiplier_is_the_conformal_quantile_of_the_ratios() -> None:
    ratios = np.arange(1, 101) / 100.0  # 0.01 .. 1.00
    assert recalibration_multiplier(ratios) == pytest.approx(0.91)  # ceil(101 * 0.9) = 91st
    assert recalibration_multiplier(ratios[:49]) == 1.0  # under 50 points: the sidecar
    assert recalibration_multiplier(np.full(60, 100.0)) == RECALIBRATION_BOUNDS[1]
    assert recalibration_multiplier(np.full(60, 0.01)) == RECALIBRATION_BOUNDS[0]
    assert recalibration_multiplier([np.nan] * 100) == 1.0


def test_a_new_model_serves_the_sidecar_and_window_0_turns_it_off(any_url: str) -> None:
    model_id = _model(any_url)
    recal = _recalibration(any_url, model_id)
    assert recal.enabled
    assert recal.multiplier() == pytest.approx(np.ones(4))
    assert recal.state() == {"enabled": True, "window": 1000, "by_horizon": {}}
    off = _recalibration(any_url, model_id, window=0)
    assert not off.enabled and off.multiplier() is None
    assert not LiveRecalibration(
        open_database(any_url), model_id=None, calibrated_methods={"cnn-ppo"}
    ).enabled


def test_racing_verifiers_recompute_the_multiplier_from_every_point(any_url: str) -> None:
    """Four replicas score 400 forecasts at once, 100 of them served already scaled by 2: the
    multiplier of each horizon is the quantile of error / sidecar radius over all 400 points
    (every ratio is error_k / 1.5 km), and uncalibrated methods count for nothing."""
    model_id = _model(any_url)
    _log(any_url, 300, model_id)
    _log(any_url, 100, model_id, multiplier=2.0)
    _log(any_url, 20, model_id, method="dead-reckoning")  # not calibrated: read by nobody
    tracks = {200_000_000 + i: _track(200_000_000 + i) for i in range(5)}
    verifiers = [
        ForecastVerifier(
            open_database(any_url),
            store=None,  # type: ignore[arg-type]
            settle_s=0.0,
            recalibration=_recalibration(any_url, model_id),
        )
        for _ in range(4)
    ]
    race(verifiers, tracks)
    reader = _recalibration(any_url, model_id)
    state = reader.state()["by_horizon"]
    for k in range(1, 5):
        row = state[str(k)]
        assert row["points"] == 400
        assert row["multiplier"] == pytest.approx(_error_km(k) / RADIUS_KM, rel=1e-9)
        assert row["sidecar_coverage"] == (1.0 if k <= 2 else 0.0)
    assert reader.multiplier() == pytest.approx([state[str(k)]["multiplier"] for k in range(1, 5)])
    for v in verifiers:
        assert v.recalibration is not None
        v.recalibration.refresh()
        assert v.recalibration.multiplier() == pytest.approx(reader.multiplier())
        v.database.dispose()


def test_the_window_keeps_the_most_recent_points(any_url: str) -> None:
    """Window 60: the 60 newest points only; the newer forecasts were served with 1.5 km scaled
    by 4 (a sidecar radius of 0.375 km), so their ratios are 4 x the older ones'."""
    model_id = _model(any_url)
    _log(any_url, 100, model_id)
    recal = _recalibration(any_url, model_id, window=60)
    verifier = ForecastVerifier(
        recal.database,
        store=None,  # type: ignore[arg-type]
        settle_s=0.0,
        recalibration=recal,
    )
    tracks = {200_000_000 + i: _track(200_000_000 + i) for i in range(5)}
    verifier.score_tracks(tracks)
    recal.refresh()
    old = recal.multiplier()
    assert old == pytest.approx([_error_km(k) / RADIUS_KM for k in range(1, 5)])
    _log(any_url, 100, model_id, multiplier=4.0, served_km=RADIUS_KM)
    verifier.score_tracks(tracks)
    recal.refresh()
    assert recal.state()["by_horizon"]["1"]["points"] == 60
    assert recal.multiplier() == pytest.approx(np.minimum(4 * np.asarray(old), 5.0))


def test_a_horizon_short_of_points_takes_the_widening_of_a_shorter_one() -> None:
    m = served_multipliers([1.3, 0.8, 2.0, 1.1], [60, 60, 10, 0], min_n=50)
    assert m == pytest.approx([1.3, 0.8, 1.0, 1.0])  # 0.8 is 2 h's own; a narrowing is not lent
    m = served_multipliers([1.3, 1.6, 1.0, 1.0], [400, 120, 49, 0], min_n=50)
    assert m == pytest.approx([1.3, 1.6, 1.6, 1.6])
    assert served_multipliers([0.5, 1.0, 1.0, 1.0], [0, 0, 0, 0]) == pytest.approx(np.ones(4))


@pytest.mark.parametrize(("served_km", "want"), [(0.5, "wider"), (3.0, "narrower")])
def test_the_radii_of_horizons_not_yet_verified_follow_the_verified_ones(
    any_url: str, served_km: float, want: str
) -> None:
    """The track ends 2 h after the forecasts' origin: their 1 and 2 h points come true, the 3
    and 4 h points cannot yet. Radii that proved too narrow at 1-2 h are widened at 3-4 h by 2
    h's factor at once; radii that proved too wide are narrowed only where verified."""
    model_id = _model(any_url)
    _log(any_url, 100, model_id, served_km=served_km)
    recal = _recalibration(any_url, model_id)
    verifier = ForecastVerifier(
        recal.database,
        store=None,  # type: ignore[arg-type]
        settle_s=0.0,
        recalibration=recal,
    )
    tracks = {200_000_000 + i: _track(200_000_000 + i, end_h=4.0) for i in range(5)}
    verifier.score_tracks(tracks)
    recal.refresh()
    own = [max(_error_km(k) / served_km, RECALIBRATION_BOUNDS[0]) for k in (1, 2)]
    state = recal.state()["by_horizon"]
    assert sorted(state) == ["1", "2"] and state["2"]["points"] == 100
    assert [state[k]["multiplier"] for k in ("1", "2")] == pytest.approx(own)
    lent = own[1] if want == "wider" else 1.0
    assert recal.multiplier() == pytest.approx([*own, lent, lent])
    assert state["2"]["served_multiplier"] == pytest.approx(own[1])
    recal.database.dispose()


def test_the_verifier_reads_a_vessel_only_once_a_report_makes_a_point_scorable(
    any_url: str,
) -> None:
    """Forecasts from EPOCH + 2 h: their first point falls due at EPOCH + 3 h. A vessel whose
    latest report is earlier (plus the settling) is passed over without its window being read;
    one whose report time is unknown is always looked at."""
    model_id = _model(any_url)
    _log(any_url, 10, model_id)
    verifier = ForecastVerifier(
        open_database(any_url),
        store=None,  # type: ignore[arg-type]
        settle_s=600.0,
    )
    first_due = EPOCH.timestamp() + 3 * 3600
    vessels = [200_000_000 + i for i in range(5)]
    assert verifier._waiting({m: first_due + 599.0 for m in vessels}) == []
    assert verifier._waiting({vessels[0]: first_due + 600.0, vessels[1]: 0.0}) == [vessels[0]]
    assert verifier._waiting({vessels[2]: math.inf, 123: math.inf}) == [vessels[2]]
    verifier.notify({vessels[3]: 7.0, vessels[4]: 1.0})
    verifier.notify({vessels[4]: 5.0})
    verifier.notify({vessels[4]: 2.0})
    assert verifier._latest == {vessels[3]: 7.0, vessels[4]: 5.0}
    verifier.database.dispose()


def test_a_replica_that_does_not_verify_serves_the_verifying_replicas_multipliers(
    any_url: str,
) -> None:
    """``VTS_VERIFICATION_INTERVAL_S=0`` on a console replica: it scores nothing, but reads the
    multipliers another replica's verifier moved (start_refresh), not only those it read at
    start."""
    import asyncio

    model_id = _model(any_url)
    _log(any_url, 100, model_id, served_km=0.5)
    scoring = ForecastVerifier(
        open_database(any_url),
        store=None,  # type: ignore[arg-type]
        settle_s=0.0,
        recalibration=_recalibration(any_url, model_id),
    )
    console = ForecastVerifier(
        open_database(any_url),
        store=None,  # type: ignore[arg-type]
        recalibration=_recalibration(any_url, model_id),
    )
    assert console.recalibration is not None
    assert console.recalibration.multiplier() == pytest.approx(np.ones(4))
    tracks = {200_000_000 + i: _track(200_000_000 + i) for i in range(5)}

    async def run() -> None:
        console.start_refresh(0.05)
        await asyncio.to_thread(scoring.score_tracks, tracks)
        await asyncio.sleep(0.5)
        await console.stop()

    asyncio.run(run())
    assert console.scored_total == 0
    want = [min(_error_km(k) / 0.5, RECALIBRATION_BOUNDS[1]) for k in range(1, 5)]
    assert console.recalibration.multiplier() == pytest.approx(want)
    scoring.database.dispose()
    console.database.dispose()
