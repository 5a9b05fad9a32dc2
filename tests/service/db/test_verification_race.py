"""Several verifiers (replicas) on one database, SQLite and a real PostgreSQL: each forecast point
is scored once, whoever wins the claim."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest

from service.core.geodesy import haversine_km
from service.db.migrate import open_database
from service.db.repository import ForecastRecord, insert_forecasts
from service.verification import ForecastVerifier, verification_summary
from service.window_store import Track

EPOCH = datetime(2000, 1, 1, tzinfo=UTC)


def _steady_track(mmsi: int, hours: float) -> Track:
    t = np.arange(0.0, hours * 3600 + 1, 300.0) + EPOCH.timestamp()
    n = t.size
    return Track(
        mmsi=mmsi,
        t_s=t,
        lat_deg=50.0 + 0.001 * np.arange(n),
        lon_deg=np.full(n, 1.0),
        sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan),
        heading_deg=np.full(n, np.nan),
        vessel_type=None,
        nav_status=None,
    )


def _log_forecasts(url: str, count: int) -> None:
    db = open_database(url)
    origin = EPOCH + timedelta(hours=2)
    records = [
        ForecastRecord(
            mmsi=100_000_000 + i % 7,
            origin_time=origin,
            origin_lat=50.0,
            origin_lon=1.0,
            points=tuple(
                {
                    "horizon_h": k,
                    "timestamp": (origin + timedelta(hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ"),
                    "lat": 50.0 + 0.01 * k,
                    "lon": 1.0,
                    "radius90_km": 1.0 * k,
                }
                for k in range(1, 5)
            ),
            method="cnn-ppo",
            model_version="v",
            history_h=10.0,
            issued_at=datetime.now(UTC),
        )
        for i in range(count)
    ]
    with db.session() as session:
        insert_forecasts(session, records=records)
    db.dispose()


def race(verifiers: list[ForecastVerifier], tracks: dict[int, Track]) -> None:
    """Every verifier scores ``tracks`` at once, each on its own thread (released together);
    raises what any of them raised."""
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


def test_two_verifiers_racing_on_one_database_score_each_point_once(any_url: str) -> None:
    """Replicas share the database: whoever claims a forecast first scores it, the other none."""
    _log_forecasts(any_url, 300)
    tracks = {100_000_000 + i: _steady_track(100_000_000 + i, 8.0) for i in range(7)}
    verifiers = [
        ForecastVerifier(open_database(any_url), store=None, settle_s=0.0)  # type: ignore[arg-type]
        for _ in range(4)
    ]
    race(verifiers, tracks)
    # 300 forecasts x 4 points, each with its reference: 2,400 rows, however the race went.
    assert sum(v.scored_total for v in verifiers) == 300 * 4 * 2
    summary = verification_summary(
        verifiers[0].database, since=EPOCH, until=datetime.now(UTC) + timedelta(seconds=1)
    )
    assert {h: s.n for h, s in summary["cnn-ppo"].items()} == {str(k): 300 for k in range(1, 5)}
    # The track moves 0.001 deg lat per 5 min: 0.012 deg/h; the points 0.01 deg/h from 2 h on.
    for k in range(1, 5):
        truth = 50.0 + 0.012 * (2 + k)
        want = float(haversine_km(50.0 + 0.01 * k, 1.0, truth, 1.0))
        assert summary["cnn-ppo"][str(k)].rmse_km == pytest.approx(want, rel=1e-9)
        assert summary["cnn-ppo"][str(k)].coverage90 == (1.0 if want <= k else 0.0)
    assert sum(v.score_tracks(tracks) for v in verifiers) == 0  # nothing twice
    for v in verifiers:
        v.database.dispose()


def test_the_api_verifies_and_answers_the_same_after_a_restart(
    any_url: str, make_client: Any
) -> None:
    """Through the app on SQLite and a real PostgreSQL: scored once, same answer after restart."""
    from tests.service.test_api_forecasts import MMSI, ingest, reports
    from tests.service.test_verification import drain, later

    client = make_client(database_url=any_url)
    since = datetime.now(UTC) - timedelta(seconds=5)
    interval = {"since": since.isoformat(), "until": (since + timedelta(hours=1)).isoformat()}
    ingest(client, reports(MMSI, 660))
    assert client.post("/v1/forecasts", json={"mmsis": [MMSI]}).status_code == 200
    for start, end in ((660, 780), (780, 960), (960, 1000)):
        ingest(client, later(MMSI, start, end))
        drain(client)
    answer = client.get("/v1/verification", params=interval).json()
    assert {m: {h: v["n"] for h, v in hs.items()} for m, hs in answer["by_method"].items()} == {
        m: {str(k): 1 for k in range(1, 5)} for m in ("cnn-ppo", "constant-velocity-reference")
    }
    client.__exit__(None, None, None)
    assert make_client(database_url=any_url).get("/v1/verification", params=interval).json() == (
        answer
    )
