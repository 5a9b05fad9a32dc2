"""Operations through the real app: keys on /v1, forecast log route, model registry, refusals."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.deps import get_store
from service.app import create_app
from service.auth import error_body, generate_key
from service.config import Settings
from service.db import repository as repo
from service.db.migrate import open_database
from service.errors import ModelError, SchemaError
from tests.service.actor_factory import build_actor
from tests.service.report_factory import steaming_north

T0 = datetime(2020, 6, 30, 0, 0, tzinfo=UTC)
MMSI = 367_000_001


def _settings(tmp_path: Path, **extra: object) -> Settings:
    model = tmp_path / "models" / "actor.onnx"
    if not model.exists():
        build_actor(model, version="ops-test-1")
    return Settings(
        database_url=f"sqlite:///{tmp_path / 'var' / 'vts.sqlite3'}",
        model_path=model,
        **extra,  # type: ignore[arg-type]
    )


def _reports(n: int, mmsi: int = MMSI) -> list[dict[str, object]]:
    """A vessel steaming north at about 10 kn, one report every 10 minutes."""
    return steaming_north(n, mmsi, T0)


def _add_key(settings: Settings, scopes: list[str]) -> str:
    db = open_database(settings.database_url)
    new = generate_key()
    with db.session() as s:
        repo.create_api_key(
            s, key_id=new.key_id, key_sha256=new.sha256, name="t", scopes=scopes, now=T0
        )
    db.dispose()
    return new.token


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(_settings(tmp_path))) as c:
        yield c


def test_model_load_is_recorded(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    for _ in range(2):
        with TestClient(create_app(settings)) as c:
            assert c.get("/readyz").json()["checks"]["database"] is True
    db = open_database(settings.database_url)
    with db.session() as s:
        (record,) = repo.list_models(s)
        assert record.version == "ops-test-1" and record.load_count == 2
    db.dispose()


def test_forecasts_are_logged_and_replayable(client: TestClient) -> None:
    assert client.post("/v1/positions/batch", json={"reports": _reports(70)}).status_code == 200
    served = client.get(f"/v1/vessels/{MMSI}/forecast", params={"horizon_h": 4}).json()
    batch = client.post("/v1/forecasts", json={"mmsis": [MMSI, 999_999_999], "horizon_h": 2})
    assert batch.status_code == 200
    ops = client.app.state.operations  # type: ignore[attr-defined]
    assert ops.writer.flush(timeout_s=10)
    r = client.get(f"/v1/vessels/{MMSI}/forecasts", params={"since": "2020-06-30T00:00:00Z"})
    assert r.status_code == 200
    logged = r.json()["forecasts"]
    assert len(logged) == 2
    assert logged[0]["points"] == served["points"] and logged[0]["origin"] == served["origin"]
    assert (
        logged[0]["method"] == served["method"]
        and logged[1]["points"] == batch.json()["forecasts"][0]["points"]
    )
    later = client.get(f"/v1/vessels/{MMSI}/forecasts", params={"since": "2020-07-01T00:00:00Z"})
    assert later.json()["forecasts"] == []
    assert client.get(f"/v1/vessels/{MMSI}/forecasts").status_code == 422  # since is required
    metrics = client.get("/metrics").text
    assert "vts_forecast_log_written_total 2.0" in metrics


def test_keys_gate_v1_by_scope(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    ingest = _add_key(settings, ["ingest"])
    read = _add_key(settings, ["read"])
    with TestClient(create_app(settings)) as c:
        one = _reports(1)[0]
        r = c.post("/v1/positions", json=one)
        assert r.status_code == 401 and r.json() == error_body(401)
        assert c.post("/v1/positions", json=one, headers={"X-API-Key": read}).status_code == 403
        assert c.post("/v1/positions", json=one, headers={"X-API-Key": ingest}).status_code == 202
        batch = {"reports": _reports(3)}
        ok = c.post("/v1/positions/batch", json=batch, headers={"X-API-Key": ingest})
        assert ok.status_code == 200
        path = f"/v1/vessels/{MMSI}/forecast"
        assert c.get(path).status_code == 401
        assert c.get(path, headers={"X-API-Key": ingest}).status_code == 403
        assert c.get(path, headers={"X-API-Key": read}).status_code == 200
        assert c.get(f"/v1/vessels/{MMSI}/track", headers={"X-API-Key": read}).status_code == 200
        wrong = c.get(path, headers={"X-API-Key": read[:-1] + ("x" if read[-1] != "x" else "y")})
        assert wrong.status_code == 401 and wrong.json() == error_body(401)
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code in (200, 503)  # open either way
        assert c.get("/metrics").status_code == 200  # open unless metrics_require_key


def test_metrics_behind_a_key_when_configured(tmp_path: Path) -> None:
    settings = _settings(tmp_path, metrics_require_key=True)
    read = _add_key(settings, ["read"])
    with TestClient(create_app(settings)) as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers={"X-API-Key": read}).status_code == 200


def test_cors_is_off_unless_configured(tmp_path: Path) -> None:
    preflight = {"Origin": "https://console.example", "Access-Control-Request-Method": "GET"}
    with TestClient(create_app(_settings(tmp_path))) as c:
        r = c.options("/v1/vessels/1/forecast", headers=preflight)
        assert "access-control-allow-origin" not in r.headers
    settings = _settings(tmp_path, cors_origins=["https://console.example"])
    _add_key(settings, ["read"])
    with TestClient(create_app(settings)) as c:
        r = c.options("/v1/vessels/1/forecast", headers=preflight)
        assert r.headers["access-control-allow-origin"] == "https://console.example"


class _BrokenStore:
    """A store whose every call fails with an unexpected error."""

    def __getattr__(self, name: str) -> object:
        async def fail(*args: object, **kwargs: object) -> None:
            raise RuntimeError("secret internal detail /etc/passwd")

        return fail


def test_no_stack_trace_in_responses(tmp_path: Path) -> None:
    app = create_app(_settings(tmp_path))
    app.dependency_overrides[get_store] = _BrokenStore
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get(f"/v1/vessels/{MMSI}/forecast")
        assert r.status_code == 500
        assert r.json() == {"detail": "internal server error"}
        assert "Traceback" not in r.text and "secret" not in r.text


def test_tampered_model_refuses_to_start(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    settings.model_path.write_bytes(settings.model_path.read_bytes() + b"\0")
    with (
        pytest.raises(ModelError, match="do not belong together"),
        TestClient(create_app(settings)),
    ):
        pass


def test_unknown_schema_refuses_to_start(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    db = open_database(settings.database_url)
    with db.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = 'ffff0000aaaa'")
    db.dispose()
    with pytest.raises(SchemaError, match="ffff0000aaaa"), TestClient(create_app(settings)):
        pass


def test_forecast_log_query_answers_503_while_the_database_is_gone(client: TestClient) -> None:
    ops = client.app.state.operations  # type: ignore[attr-defined]
    saved, ops.database = ops.database, None
    try:
        r = client.get(f"/v1/vessels/{MMSI}/forecasts", params={"since": "2020-01-01T00:00:00Z"})
        assert r.status_code == 503 and "retry-after" in r.headers
    finally:
        ops.database = saved


def test_openapi_declares_the_key_scheme(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["ApiKey"]["name"] == "X-API-Key"
    for path, operations in doc["paths"].items():
        for operation in operations.values():
            has_key = operation.get("security") == [{"ApiKey": []}]
            assert has_key == path.startswith("/v1/"), path
            if has_key:
                assert {"401", "403"} <= set(operation["responses"])
