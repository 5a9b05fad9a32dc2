"""API keys: the guard's decisions and the middleware on a small ASGI app, with a real database."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI

from service.auth import (
    ApiKeyMiddleware,
    KeyEntry,
    KeyGuard,
    KeySnapshot,
    error_body,
    generate_key,
    load_snapshot,
    required_scope,
)
from service.db import repository as repo
from service.db.engine import Database
from service.db.migrate import open_database

NOW = datetime(2026, 1, 1, tzinfo=UTC)


def _db(tmp_path: Path) -> Database:
    return open_database(f"sqlite:///{tmp_path / 'keys.sqlite3'}")


def _add_key(db: Database, scopes: list[str]) -> str:
    new = generate_key()
    with db.session() as s:
        repo.create_api_key(
            s, key_id=new.key_id, key_sha256=new.sha256, name="t", scopes=scopes, now=NOW
        )
    return new.token


def test_scopes_by_route() -> None:
    def need(method: str, path: str, metrics: bool = False) -> str | None:
        return required_scope(method, path, metrics_require_key=metrics)

    assert need("POST", "/v1/positions") == "ingest"
    assert need("POST", "/v1/positions/batch") == "ingest"
    assert need("GET", "/v1/vessels/1/forecast") == "read"
    assert need("POST", "/v1/forecasts") == "read"
    assert need("GET", "/v1/vessels/1/track") == "read"
    assert need("GET", "/v1/vessels/1/forecasts") == "read"
    assert need("GET", "/healthz") is None and need("GET", "/readyz") is None
    assert need("GET", "/metrics") is None
    assert need("GET", "/metrics", metrics=True) == "read"


def _app(guard: KeyGuard, *, metrics_require_key: bool = False) -> FastAPI:
    app = FastAPI()

    @app.post("/v1/positions")
    async def ingest() -> dict[str, bool]:
        return {"ok": True}

    @app.get("/v1/vessels/{mmsi}/forecast")
    async def read(mmsi: int) -> dict[str, int]:
        return {"mmsi": mmsi}

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/metrics")
    async def metrics() -> str:
        return "m"

    app.add_middleware(ApiKeyMiddleware, guard=guard, metrics_require_key=metrics_require_key)
    return app


async def _status(app: FastAPI, method: str, path: str, key: str | None = None) -> httpx.Response:
    headers = {"X-API-Key": key} if key is not None else {}
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
        return await client.request(method, path, headers=headers)


def test_open_until_the_first_key_then_scoped(tmp_path: Path) -> None:
    db = _db(tmp_path)
    guard = KeyGuard(lambda: load_snapshot(db), refresh_s=0.0)
    guard.prime()
    app = _app(guard)

    async def run() -> None:
        assert (await _status(app, "POST", "/v1/positions")).status_code == 200
        ingest = _add_key(db, ["ingest"])
        read = _add_key(db, ["read"])
        guard.prime()
        r = await _status(app, "POST", "/v1/positions")
        assert r.status_code == 401 and r.json() == error_body(401)
        assert (await _status(app, "POST", "/v1/positions", ingest)).status_code == 200
        r = await _status(app, "POST", "/v1/positions", read)
        assert r.status_code == 403 and r.json() == error_body(403)
        assert (await _status(app, "GET", "/v1/vessels/5/forecast", read)).status_code == 200
        assert (await _status(app, "GET", "/v1/vessels/5/forecast", ingest)).status_code == 403
        forged = read[:-4] + ("AAAA" if not read.endswith("AAAA") else "BBBB")
        r = await _status(app, "GET", "/v1/vessels/5/forecast", forged)
        assert r.status_code == 401 and r.json() == {"detail": "unauthorized"}
        assert (await _status(app, "GET", "/v1/vessels/5/forecast", "junk")).status_code == 401
        assert (await _status(app, "GET", "/healthz")).status_code == 200
        assert (await _status(app, "GET", "/metrics")).status_code == 200

    asyncio.run(run())
    db.dispose()


def test_revoked_key_is_refused_and_revoking_all_keeps_it_closed(tmp_path: Path) -> None:
    db = _db(tmp_path)
    token = _add_key(db, ["ingest", "read"])
    guard = KeyGuard(lambda: load_snapshot(db), refresh_s=0.0)
    guard.prime()
    app = _app(guard, metrics_require_key=True)

    async def run() -> None:
        assert (await _status(app, "GET", "/metrics")).status_code == 401
        assert (await _status(app, "GET", "/metrics", token)).status_code == 200
        with db.session() as s:
            (key,) = repo.list_api_keys(s)
            repo.revoke_api_key(s, key_id=key.key_id, now=NOW)
        guard.prime()
        assert (await _status(app, "GET", "/v1/vessels/1/forecast", token)).status_code == 401
        assert (await _status(app, "GET", "/v1/vessels/1/forecast")).status_code == 401

    asyncio.run(run())
    db.dispose()


def test_keys_stay_known_while_the_database_is_down() -> None:
    new = generate_key()
    calls = {"n": 0}

    def loader() -> KeySnapshot:
        calls["n"] += 1
        if calls["n"] > 1:
            raise OSError("database down")
        return KeySnapshot(
            enforced=True, active={new.key_id: KeyEntry(new.sha256, frozenset({"read"}))}
        )

    guard = KeyGuard(loader, refresh_s=0.0)

    async def run() -> None:
        assert await guard.decide(new.token, "read") == 200  # first load waits
        for _ in range(3):
            await guard.refresh()  # fails: the database is down
            assert await guard.decide(new.token, "read") == 200  # the last copy is kept
            assert await guard.decide(None, "read") == 401

    asyncio.run(run())
    assert calls["n"] >= 4


def test_unknown_key_table_fails_closed() -> None:
    def loader() -> KeySnapshot:
        raise OSError("database down")

    guard = KeyGuard(loader, refresh_s=60.0)
    assert asyncio.run(guard.decide("vts_x", "read")) == 503


@pytest.mark.parametrize("scope", ["ingest", "read"])
def test_token_never_stored(tmp_path: Path, scope: str) -> None:
    db = _db(tmp_path)
    token = _add_key(db, [scope])
    raw = (tmp_path / "keys.sqlite3").read_bytes()
    assert token.encode() not in raw
    db.dispose()
