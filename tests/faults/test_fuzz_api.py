"""Schemathesis fuzz of the OpenAPI schema through the ASGI app: no 5xx, no hang.

The app runs once for the module (its lifespan open in a TestClient: in-process store, SQLite
forecast log, a test actor, a few vessels ingested so that vessel routes have something to
answer); schemathesis then generates requests from ``/openapi.json`` for every operation, a
bounded number of examples each.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings

from service.app import create_app
from service.config import Settings
from tests.service.actor_factory import build_actor

T0 = datetime(2020, 6, 30, 0, 0, tzinfo=UTC)


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    root = tmp_path_factory.mktemp("fuzz")
    model = root / "actor.onnx"
    build_actor(model)
    app = create_app(Settings(database_url=f"sqlite:///{root / 'vts.sqlite3'}", model_path=model))
    with TestClient(app, raise_server_exceptions=False) as c:
        reports = [
            {
                "mmsi": 367_000_000 + v,
                "timestamp": (T0 + timedelta(minutes=10 * i)).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "lat": 40.0 + 0.02 * i,
                "lon": -74.0 + 0.01 * v,
            }
            for v in range(3)
            for i in range(66)
        ]
        assert c.post("/v1/positions/batch", json={"reports": reports}).status_code == 200
        yield c


#: The schema as the app publishes it (building the app opens nothing; the lifespan does).
schema = schemathesis.openapi.from_dict(create_app(Settings(database_url="sqlite://")).openapi())


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.function_scoped_fixture,
    ],
)
def test_no_server_errors(case: Any, client: TestClient) -> None:
    kwargs = case.as_transport_kwargs(base_url="http://testserver")
    data = kwargs.pop("data", None)
    kwargs.pop("cookies", None)
    response = client.request(**kwargs, content=data, timeout=10)
    assert response.status_code < 500, f"{case.method} {case.path}: {response.text[:300]}"
    assert "Traceback" not in response.text
