"""Bring the database to the schema this release knows, or refuse with a clear message.

At start-up the service calls :func:`open_database`: it upgrades an older schema (or an empty
database) to Alembic ``head`` and raises :class:`~service.errors.SchemaError` on a schema it does
not know (a revision from a newer release, or this project's tables without Alembic's version
table). On PostgreSQL the check and upgrade run under a transaction-scoped advisory lock, so
replicas starting together migrate once.
"""

from __future__ import annotations

from pathlib import Path

from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError
from sqlalchemy import Connection, Engine, inspect, text
from sqlalchemy.engine import URL
from sqlalchemy.exc import OperationalError

from alembic import command
from service.config import PROJECT_ROOT
from service.db.engine import Database
from service.db.models import Base
from service.errors import DatabaseUnavailableError, SchemaError

#: The migration scripts (``alembic/`` at the repository root, copied into the image).
ALEMBIC_DIR = PROJECT_ROOT / "alembic"
#: Arbitrary constant naming this project's advisory lock on PostgreSQL.
MIGRATION_LOCK_KEY = 0x7654_0001


def alembic_config(script_location: Path = ALEMBIC_DIR) -> Config:
    """An Alembic configuration for programmatic use (no ini file, no logging set-up)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(script_location))
    cfg.attributes["configure_logger"] = False
    return cfg


def head_revisions(cfg: Config | None = None) -> tuple[str, ...]:
    """The head revision(s) of the shipped migration scripts."""
    return tuple(ScriptDirectory.from_config(cfg or alembic_config()).get_heads())


def current_revisions(conn: Connection) -> tuple[str, ...]:
    """The revision(s) stamped in the database (empty when it was never migrated)."""
    return tuple(MigrationContext.configure(conn).get_current_heads())


def ensure_schema(engine: Engine, *, upgrade: bool = True, cfg: Config | None = None) -> str:
    """Check the schema and upgrade it to head; return the revision it is at afterwards.

    Raises SchemaError on an unknown revision, on this project's tables without a version stamp,
    or (with ``upgrade=False``) on a schema older than head.
    """
    cfg = cfg or alembic_config()
    script = ScriptDirectory.from_config(cfg)
    heads = tuple(script.get_heads())
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
        current = current_revisions(conn)
        for rev in current:
            try:
                known = script.get_revision(rev)
            except CommandError:
                known = None
            if known is None:
                raise SchemaError(
                    f"database schema revision {rev!r} is not one this release knows (its "
                    f"migrations end at {', '.join(heads)}); it was probably migrated by a newer "
                    "release: run that release, or point VTS_DATABASE_URL at another database"
                )
        if not current:
            ours = sorted(set(Base.metadata.tables) & set(inspect(conn).get_table_names()))
            if ours:
                raise SchemaError(
                    f"database has tables {', '.join(ours)} but no alembic_version stamp, so "
                    "their schema is unknown: restore the stamp or use an empty database"
                )
        if set(current) == set(heads):
            return ",".join(heads)
        if not upgrade:
            raise SchemaError(
                f"database schema is at {', '.join(current) or 'nothing'}, this release needs "
                f"{', '.join(heads)}: run 'alembic upgrade head'"
            )
        cfg.attributes["connection"] = conn
        try:
            command.upgrade(cfg, "head")
        finally:
            cfg.attributes.pop("connection", None)
    return ",".join(heads)


def open_database(url: str | URL, *, upgrade: bool = True) -> Database:
    """Connect, migrate to head (or refuse on an unknown schema) and return the database.

    Raises DatabaseUnavailableError when the server does not answer, SchemaError as above.
    """
    database = Database(url)
    try:
        ensure_schema(database.engine, upgrade=upgrade)
    except OperationalError as exc:
        database.dispose()
        raise DatabaseUnavailableError(
            f"cannot reach the database at {database.url.render_as_string(hide_password=True)}: "
            f"{exc.orig or exc}"
        ) from None
    except BaseException:
        database.dispose()
        raise
    return database
