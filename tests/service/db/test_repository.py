"""The repository layer on SQLite and PostgreSQL: registry, forecast log, keys."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from service.auth import generate_key, hash_token
from service.core.model_card import ModelCard
from service.db import repository as repo
from service.db.engine import Database
from service.db.migrate import open_database
from service.errors import ModelError
from tests.service.actor_factory import build_actor

T0 = datetime(2020, 6, 30, 2, 0, tzinfo=UTC)


@pytest.fixture
def db(any_url: str) -> Iterator[Database]:
    database = open_database(any_url)
    yield database
    database.dispose()


def _record(
    mmsi: int, origin: datetime, *, issued: datetime, method: str = "cnn-ppo"
) -> repo.ForecastRecord:
    points = tuple(
        {
            "horizon_h": k,
            "timestamp": (origin + timedelta(hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "lat": 47.0 + 0.01 * k,
            "lon": -122.0 - 0.02 * k,
        }
        for k in range(1, 5)
    )
    return repo.ForecastRecord(
        mmsi=mmsi,
        origin_time=origin,
        origin_lat=47.0,
        origin_lon=-122.0,
        points=points,
        method=method,
        model_version="v1",
        history_h=10.0,
        issued_at=issued,
    )


def test_model_load_is_recorded_and_counted(db: Database, tmp_path: Path) -> None:
    card = build_actor(tmp_path / "actor.onnx", version="reg-1")
    card = card.model_copy(update={"metrics": {"rmse_km_1h": 1.23}})
    with db.session() as s:
        first = repo.record_model_load(s, onnx_path=tmp_path / "actor.onnx", card=card, now=T0)
        first_id = first.id
    later = T0 + timedelta(hours=1)
    with db.session() as s:
        again = repo.record_model_load(s, onnx_path=tmp_path / "actor.onnx", card=card, now=later)
        assert again.id == first_id
    with db.session() as s:
        (row,) = repo.list_models(s)
        assert (row.name, row.version, row.onnx_sha256) == ("cnn-ppo", "reg-1", card.onnx_sha256)
        assert row.metrics == {"rmse_km_1h": 1.23}
        assert ModelCard.model_validate(row.card) == card
        assert (row.first_loaded_at, row.last_loaded_at, row.load_count) == (T0, later, 2)


def test_model_whose_hash_differs_from_its_sidecar_is_refused(db: Database, tmp_path: Path) -> None:
    path = tmp_path / "actor.onnx"
    card = build_actor(path)
    path.write_bytes(path.read_bytes() + b"\0")  # tampered after export
    with pytest.raises(ModelError, match="do not belong together"), db.session() as s:
        repo.record_model_load(s, onnx_path=path, card=card, now=T0)
    with db.session() as s:
        assert repo.list_models(s) == []


def test_forecast_log_query_by_vessel_and_time(db: Database) -> None:
    issued = datetime(2026, 1, 1, tzinfo=UTC)
    records = [
        _record(mmsi, T0 + timedelta(minutes=10 * i), issued=issued)
        for i in range(6)
        for mmsi in (111, 222)
    ]
    with db.session() as s:
        assert repo.insert_forecasts(s, records=records) == 12
    with db.session() as s:
        got = repo.forecasts_for_vessel(s, mmsi=111, since=T0 + timedelta(minutes=20))
        assert [e.origin_time for e in got] == [T0 + timedelta(minutes=m) for m in (20, 30, 40, 50)]
        assert all(e.mmsi == 111 and e.horizon_h == 4 for e in got)
        assert got[0].points == list(records[4].points)
        assert got[0].issued_at == issued
        bounded = repo.forecasts_for_vessel(
            s, mmsi=222, since=T0, until=T0 + timedelta(minutes=30), limit=2
        )
        assert [e.origin_time for e in bounded] == [T0, T0 + timedelta(minutes=10)]
        assert repo.forecasts_for_vessel(s, mmsi=333, since=T0) == []


def test_pending_forecasts_due_by_and_next_due(db: Database) -> None:
    """``pending_forecasts(due_by=...)`` returns exactly the pending forecasts whose next point
    is at or before ``due_by`` (what the unfiltered read gives, filtered by hand), oldest
    first; ``next_due_by_vessel`` the earliest next point per vessel."""
    issued = datetime(2026, 1, 1, tzinfo=UTC)
    records = [
        _record(mmsi, T0 + timedelta(minutes=20 * i), issued=issued)
        for i in range(15)
        for mmsi in (111, 222)
    ]
    with db.session() as s:
        repo.insert_forecasts(s, records=records)
        entries = repo.pending_forecasts(s, mmsis=[111, 222])
        # Points already verified: 0..4 in turn, so every claim count occurs.
        claims = [(e.id, 0, i % 5) for i, e in enumerate(entries) if i % 5]
        repo.claim_many(s, claims=claims)
    due_by = T0 + timedelta(hours=3, minutes=10)
    with db.session() as s:
        pending = repo.pending_forecasts(s, mmsis=[111, 222])
        assert all(e.scored_h < e.horizon_h for e in pending) and len(pending) < len(records)
        expected = [
            e.id for e in pending if e.origin_time + timedelta(hours=e.scored_h + 1) <= due_by
        ]
        got = repo.pending_forecasts(s, mmsis=[111, 222], due_by=due_by)
        assert [e.id for e in got] == expected and 0 < len(got) < len(pending)
        assert [(e.origin_time, e.id) for e in got] == sorted((e.origin_time, e.id) for e in got)
        due = repo.next_due_by_vessel(s, mmsis=[111, 222, 333])
        for mmsi in (111, 222):
            want = min(
                (e.origin_time + timedelta(hours=e.scored_h + 1)).timestamp()
                for e in pending
                if e.mmsi == mmsi
            )
            assert due[mmsi] == want
        assert 333 not in due


def test_retention_deletes_only_old_entries(db: Database) -> None:
    now = datetime(2026, 1, 8, tzinfo=UTC)
    old = [_record(1, T0, issued=now - timedelta(days=8)) for _ in range(3)]
    new = [_record(1, T0, issued=now - timedelta(days=1)) for _ in range(2)]
    with db.session() as s:
        repo.insert_forecasts(s, records=old + new)
    with db.session() as s:
        assert repo.delete_forecasts_before(s, cutoff=now - timedelta(days=7)) == 3
    with db.session() as s:
        assert repo.count_forecasts(s) == 2


def test_api_keys_are_stored_hashed_and_revocable(db: Database) -> None:
    new = generate_key()
    with db.session() as s:
        key = repo.create_api_key(
            s, key_id=new.key_id, key_sha256=new.sha256, name="console", scopes=["read"], now=T0
        )
        assert key.scope_set == {"read"}
    with db.session() as s:
        (stored,) = repo.list_api_keys(s)
        assert stored.key_sha256 == hash_token(new.token) != new.token
        assert new.token not in repr(vars(stored))
        assert stored.revoked_at is None
    with db.session() as s:
        assert repo.revoke_api_key(s, key_id=new.key_id, now=T0 + timedelta(hours=1))
        assert repo.revoke_api_key(s, key_id=new.key_id, now=T0 + timedelta(hours=2))
        assert not repo.revoke_api_key(s, key_id="000000000000", now=T0)
    with db.session() as s:
        got = repo.get_api_key(s, key_id=new.key_id)
        assert got is not None and got.revoked_at == T0 + timedelta(hours=1)


def test_scopes_are_validated() -> None:
    assert repo.normalise_scopes(["read", "ingest", "read"]) == "ingest,read"
    with pytest.raises(ValueError, match="subset"):
        repo.normalise_scopes(["admin"])
    with pytest.raises(ValueError, match="subset"):
        repo.normalise_scopes([])


def test_naive_datetimes_are_refused(db: Database) -> None:
    with pytest.raises(Exception, match="naive datetime"), db.session() as s:
        repo.insert_forecasts(s, records=[_record(1, T0.replace(tzinfo=None), issued=T0)])


@pytest.mark.parametrize(
    "value",
    [
        [{"horizon_h": 1, "timestamp": "2020-06-30T03:00:00Z", "lat": 47.123456789, "lon": -0.0}],
        {"a": [1, 2.5, True, "é"], "b": {"c": 1e-7, "d": 12345678901234.5}},
        {"nan": float("nan"), "inf": float("-inf")},  # json.dumps' NaN / -Infinity, as before
        {"none": None, "text": "null"},
        {1: "an int key"},  # orjson refuses it; json.dumps makes it "1"
        {"big": 2**70},
    ],
)
def test_json_columns_mean_what_json_dumps_meant(value: object) -> None:
    import json
    import math

    from service.db.engine import dumps_json

    def same(a: object, b: object) -> bool:
        if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
            return math.isnan(b)
        if isinstance(a, dict) and isinstance(b, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list) and isinstance(b, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b and type(a) is type(b)

    assert same(json.loads(dumps_json(value)), json.loads(json.dumps(value)))


def test_json_columns_refuse_what_json_dumps_refused() -> None:
    from dataclasses import dataclass

    from service.db.engine import dumps_json

    @dataclass
    class Point:
        lat: float

    for value in ({"when": datetime(2020, 6, 30, tzinfo=UTC)}, [Point(1.0)], {"s": {1, 2}}):
        with pytest.raises(TypeError):
            dumps_json(value)


def test_logged_points_read_back_exactly(db: Database) -> None:
    """The forecast log's JSON (written by orjson) reads back bit for bit on either database."""
    points = tuple(
        {
            "horizon_h": k,
            "timestamp": f"2020-06-30T0{2 + k}:00:00Z",
            "lat": 47.0 + 0.1 / 3 * k,
            "lon": -122.0 - 1e-9 * k,
            "radius90_km": 2.0 / 3.0 * k,
        }
        for k in range(1, 5)
    )
    record = repo.ForecastRecord(
        mmsi=1,
        origin_time=T0,
        origin_lat=47.0,
        origin_lon=-122.0,
        points=points,
        method="cnn-ppo",
        model_version="v1",
        history_h=10.0,
        issued_at=T0,
        radius_multiplier=(1.0, 1.0 / 3.0, 2.5, 1e300),
    )
    with db.session() as s:
        repo.insert_forecasts(s, records=[record])
    with db.session() as s:
        (got,) = repo.forecasts_for_vessel(s, mmsi=1, since=T0)
        assert got.points == list(points)
        assert got.radius_multiplier == [1.0, 1.0 / 3.0, 2.5, 1e300]
