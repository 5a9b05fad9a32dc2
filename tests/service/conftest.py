"""Fixtures of the service tests: a real ONNX actor, settings and a client of the ASGI app."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import DEFAULT_MODEL_PATH, Settings
from service.core.features import FeatureConfig
from tests.service.actor_factory import build_actor
from tests.service.stores import (
    REDIS_URL,
    delete_cluster_prefix,
    delete_prefix,
    redis_cluster,
    test_prefix,
)

#: The small test actor: the exported model's I/O on a 16 x 16 raster.
TEST_FEATURES = FeatureConfig(grid_n=16)


@pytest.fixture()
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(scope="session")
def actor_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real (small) ONNX actor with its sidecar, built for the session."""
    path = tmp_path_factory.mktemp("model") / "cnn_ppo_actor.onnx"
    build_actor(path, TEST_FEATURES)
    return path


@pytest.fixture(scope="session")
def serving_model_path(actor_path: Path) -> Path:
    """The committed model once it exists, else the test actor."""
    return DEFAULT_MODEL_PATH if DEFAULT_MODEL_PATH.is_file() else actor_path


@pytest.fixture()
def make_client(actor_path: Path, tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Build a started app (lifespan run) from settings overrides; closed after the test.

    Defaults: the test actor, the in-process store and a SQLite database of the test's own.
    """
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        overrides.setdefault("model_path", actor_path)
        overrides.setdefault("redis_url", None)
        overrides.setdefault("database_url", f"sqlite:///{tmp_path / f'vts{len(clients)}.sqlite3'}")
        settings = Settings(**overrides)
        client = TestClient(create_app(settings), raise_server_exceptions=True)
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)


@pytest.fixture()
def client(make_client: Callable[..., TestClient]) -> TestClient:
    """An app with the in-process store and the test actor."""
    return make_client()


@pytest.fixture(params=["in-process", "redis", "redis-cluster"])
def store_kind(request: pytest.FixtureRequest) -> Iterator[dict[str, Any]]:
    """``make_client`` overrides for each window store; the Redis ones (a plain server and a
    private Redis Cluster) under a private prefix, deleted afterwards."""
    if request.param == "in-process":
        yield {}
        return
    prefix = test_prefix()
    if request.param == "redis-cluster":
        url = request.getfixturevalue("redis_cluster_url")
        yield {"redis_url": url, "redis_key_prefix": prefix, "redis_cluster": True}
        asyncio.run(delete_cluster_prefix(url, prefix))
        return
    yield {"redis_url": REDIS_URL, "redis_key_prefix": prefix}
    asyncio.run(delete_prefix(REDIS_URL, prefix))


@pytest.fixture(scope="session")
def redis_cluster_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private three-node Redis Cluster for the session (its first node's URL)."""
    with redis_cluster(tmp_path_factory.mktemp("redis-cluster")) as url:
        yield url
