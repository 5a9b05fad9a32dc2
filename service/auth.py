"""API keys: token format, hashing, and the ASGI middleware that enforces scopes on ``/v1``.

A token is ``vts_<key_id>_<secret>``: ``key_id`` (12 hex digits) is public and names the key in
``vts keys list``; ``secret`` is 256 random bits. Only the sha256 of the whole token is stored,
which is safe for tokens of this entropy (no password stretching needed), compared in constant
time.

Enforcement is on as soon as the key table holds any key, revoked ones included (revoking the last
key never opens the API). ``POST /v1/positions*`` needs the ``ingest`` scope, every other ``/v1``
route ``read``; ``/metrics`` needs ``read`` when ``metrics_require_key`` is set; ``/healthz``,
``/readyz`` and the docs stay open. A missing, unknown or revoked key gets 401, a key without the
scope 403, both with a fixed body that says nothing more. The key table is cached in memory and
re-read every ``refresh_s`` seconds (so ``vts keys create|revoke`` takes effect within that), and
the last good copy is kept while the database is down.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from starlette.types import ASGIApp, Receive, Scope, Send

from service.db.engine import Database
from service.db.repository import list_api_keys

log = logging.getLogger("vts.auth")

HEADER = "x-api-key"
TOKEN_RE = re.compile(r"^vts_([0-9a-f]{12})_[A-Za-z0-9_-]{20,}$")
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/docs", "/redoc", "/openapi.json"})


@dataclass(frozen=True)
class NewKey:
    """A freshly generated key: ``token`` is shown once and then only its hash is kept."""

    key_id: str
    token: str
    sha256: str


def hash_token(token: str) -> str:
    """Hex sha256 of a token."""
    return hashlib.sha256(token.encode()).hexdigest()


def generate_key() -> NewKey:
    """A new random token with its public id and hash."""
    key_id = secrets.token_hex(6)
    token = f"vts_{key_id}_{secrets.token_urlsafe(32)}"
    return NewKey(key_id=key_id, token=token, sha256=hash_token(token))


@dataclass(frozen=True)
class KeyEntry:
    """What the guard needs of one active key."""

    sha256: str
    scopes: frozenset[str]


@dataclass(frozen=True)
class KeySnapshot:
    """The key table as the guard last read it."""

    enforced: bool
    """True when the table holds any key at all (then every /v1 request needs one)."""
    active: dict[str, KeyEntry] = field(default_factory=dict)
    """Unrevoked keys by key_id."""


def load_snapshot(database: Database) -> KeySnapshot:
    """Read the key table."""
    with database.session() as session:
        keys = list_api_keys(session)
        active = {
            k.key_id: KeyEntry(sha256=k.key_sha256, scopes=k.scope_set)
            for k in keys
            if k.revoked_at is None
        }
        return KeySnapshot(enforced=bool(keys), active=active)


def required_scope(method: str, path: str, *, metrics_require_key: bool) -> str | None:
    """The scope a request needs, or None for an open route."""
    if path in OPEN_PATHS:
        return None
    if path == "/metrics" or path.startswith("/metrics/"):
        return "read" if metrics_require_key else None
    if path == "/v1" or path.startswith("/v1/"):
        if path.startswith("/v1/positions") and method == "POST":
            return "ingest"
        return "read"
    return None


class KeyGuard:
    """Decides 200/401/403/503 for a token and a scope from a cached key snapshot."""

    def __init__(
        self,
        loader: Callable[[], KeySnapshot],
        *,
        refresh_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.loader = loader
        self.refresh_s = refresh_s
        self.clock = clock
        self._snapshot: KeySnapshot | None = None
        self._loaded_at = float("-inf")
        self._refreshing: asyncio.Task[None] | None = None

    def prime(self) -> None:
        """Load the table now (start-up, synchronously); failures leave the guard closed."""
        try:
            self._snapshot = self.loader()
            self._loaded_at = self.clock()
        except Exception as exc:
            log.warning("api keys: cannot read the key table: %s", exc)

    async def _refresh(self) -> None:
        try:
            snapshot = await asyncio.to_thread(self.loader)
        except Exception as exc:
            log.warning("api keys: refresh failed, keeping the last key table: %s", exc)
            self._loaded_at = self.clock()  # retry after another refresh_s, not on every request
            return
        self._snapshot = snapshot
        self._loaded_at = self.clock()

    async def refresh(self) -> None:
        """Re-read the key table now (a failure keeps the last table)."""
        await self._refresh()

    async def snapshot(self) -> KeySnapshot | None:
        """The cached table; refreshed in the background when stale (waits only on first load)."""
        if self.clock() - self._loaded_at >= self.refresh_s and (
            self._refreshing is None or self._refreshing.done()
        ):
            self._refreshing = asyncio.create_task(self._refresh())
        if self._snapshot is None and self._refreshing is not None:
            await asyncio.shield(self._refreshing)
        return self._snapshot

    async def decide(self, token: str | None, scope: str) -> int:
        """HTTP status for this request: 200 (let through), 401, 403 or 503 (keys unknown)."""
        snap = await self.snapshot()
        if snap is None:
            return 503
        if not snap.enforced:
            return 200
        if not token:
            return 401
        match = TOKEN_RE.match(token)
        entry = snap.active.get(match.group(1)) if match else None
        if entry is None or not hmac.compare_digest(entry.sha256, hash_token(token)):
            return 401
        return 200 if scope in entry.scopes else 403


_BODIES = {
    401: (b'{"detail":"unauthorized"}', [(b"www-authenticate", b"ApiKey header=X-API-Key")]),
    403: (b'{"detail":"forbidden"}', []),
    503: (b'{"detail":"authentication unavailable"}', [(b"retry-after", b"5")]),
}


class ApiKeyMiddleware:
    """Pure ASGI middleware applying :class:`KeyGuard` to every HTTP request."""

    def __init__(self, app: ASGIApp, *, guard: KeyGuard, metrics_require_key: bool) -> None:
        self.app = app
        self.guard = guard
        self.metrics_require_key = metrics_require_key

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Answer 401/403/503 itself, or pass the request on."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        needed = required_scope(
            scope["method"], scope["path"], metrics_require_key=self.metrics_require_key
        )
        if needed is None:
            await self.app(scope, receive, send)
            return
        token = None
        for name, value in scope["headers"]:
            if name == b"x-api-key":
                token = value.decode("latin-1").strip()
                break
        status = await self.guard.decide(token, needed)
        if status == 200:
            await self.app(scope, receive, send)
            return
        body, extra = _BODIES[status]
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            *extra,
        ]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def error_body(status: int) -> dict[str, str]:
    """The fixed JSON body sent with ``status`` (tests compare against it)."""
    result: dict[str, str] = json.loads(_BODIES[status][0])
    return result
