"""Engine and session factory from ``VTS_DATABASE_URL``.

SQLite (the default, a file under ``var/``) gets its folder created, WAL journaling, foreign keys
and a busy timeout; PostgreSQL goes through psycopg 3 (``postgresql+psycopg://``; a bare
``postgresql://`` is rewritten to it) with pre-ping and a short connect timeout, so a database
that is down fails fast instead of hanging a worker.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import orjson
from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.engine import URL
from sqlalchemy.orm import Session, sessionmaker

#: Seconds a PostgreSQL connection attempt may take before the database counts as down.
CONNECT_TIMEOUT_S = 3
#: Milliseconds SQLite waits on a lock held by another connection.
SQLITE_BUSY_TIMEOUT_MS = 5_000


def normalise_url(url: str | URL) -> URL:
    """Parse a database URL; plain ``postgresql://`` / ``postgres://`` -> psycopg 3 driver."""
    parsed = make_url(url) if isinstance(url, str) else url
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


#: orjson writes these types itself where json.dumps refuses them; passed through, they fail
#: orjson and go to json.dumps (which refuses them, as before).
_ORJSON_OPTIONS = orjson.OPT_PASSTHROUGH_DATETIME | orjson.OPT_PASSTHROUGH_DATACLASS


def dumps_json(value: Any) -> str:
    """The text of a JSON column: what ``json.dumps`` means, written by orjson where that is the
    same (several times faster; the forecast log's points were its writer's largest cost).

    orjson writes NaN and infinities as ``null`` where ``json.dumps`` writes ``NaN`` /
    ``Infinity``, and refuses what ``json.dumps`` may take (non-string keys, integers beyond 64
    bits): a value it refuses, or whose text holds ``null`` at all, is written by ``json.dumps``
    as before. Only the spacing differs (compact); every value reads back the same."""
    try:
        text = orjson.dumps(value, option=_ORJSON_OPTIONS)
    except TypeError:
        return json.dumps(value)
    if b"null" in text:
        return json.dumps(value)
    return text.decode()


def sqlite_file(url: URL) -> Path | None:
    """The database file of a SQLite URL (None for in-memory or another backend)."""
    if url.get_backend_name() != "sqlite" or url.database in (None, "", ":memory:"):
        return None
    return Path(str(url.database))


def make_engine(url: str | URL) -> Engine:
    """Build the engine for ``url``; for a SQLite file, create its folder first."""
    parsed = normalise_url(url)
    kwargs: dict[str, Any] = {"future": True, "json_serializer": dumps_json}
    if parsed.get_backend_name() == "sqlite":
        path = sqlite_file(parsed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        kwargs["connect_args"] = {"check_same_thread": False}
    elif parsed.get_backend_name() == "postgresql":
        kwargs.update(
            pool_pre_ping=True,
            pool_size=5,
            max_overflow=5,
            pool_timeout=CONNECT_TIMEOUT_S,
            connect_args={"connect_timeout": CONNECT_TIMEOUT_S},
        )
    engine = create_engine(parsed, **kwargs)
    if parsed.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    """Foreign keys on, WAL for concurrent readers, wait on locks instead of failing."""
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.execute("PRAGMA journal_mode=WAL")  # in-memory databases answer "memory": harmless
    cursor.close()


class Database:
    """One engine and its session factory, owned by the app's lifespan or a CLI command."""

    def __init__(self, url: str | URL) -> None:
        self.url = normalise_url(url)
        self.engine = make_engine(self.url)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session in a transaction: committed on success, rolled back on any error."""
        with self._sessions.begin() as session:
            yield session

    def ping(self) -> bool:
        """True when a trivial query answers (readiness)."""
        try:
            with self.engine.connect() as conn:
                conn.exec_driver_sql("SELECT 1")
        except Exception:
            return False
        return True

    def dispose(self) -> None:
        """Close every pooled connection."""
        self.engine.dispose()

    def __repr__(self) -> str:
        return f"Database({self.url.render_as_string(hide_password=True)!r})"
