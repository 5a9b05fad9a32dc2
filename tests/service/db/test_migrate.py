"""Migrations on SQLite and PostgreSQL: upgrade, schema == ORM, round trip, unknown schema."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from alembic import command
from service.db.engine import Database, make_engine, normalise_url
from service.db.migrate import alembic_config, ensure_schema, head_revisions, open_database
from service.db.models import Base
from service.errors import DatabaseUnavailableError, SchemaError

TABLES = {"api_keys", "forecast_log", "model_registry"}


def _tables(db: Database) -> set[str]:
    return set(inspect(db.engine).get_table_names())


def test_upgrade_builds_the_orm_schema(any_url: str) -> None:
    db = open_database(any_url)
    try:
        assert _tables(db) >= TABLES
        with db.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert ctx.get_current_heads() == head_revisions()
            assert compare_metadata(ctx, Base.metadata) == []
        indexes = {ix["name"] for ix in inspect(db.engine).get_indexes("forecast_log")}
        assert {"ix_forecast_log_mmsi_origin_time", "ix_forecast_log_issued_at"} <= indexes
    finally:
        db.dispose()


def test_second_start_is_a_no_op(any_url: str) -> None:
    open_database(any_url).dispose()
    db = open_database(any_url, upgrade=False)  # already at head: no upgrade needed
    db.dispose()


def test_downgrade_upgrade_round_trip_keeps_working(any_url: str) -> None:
    db = open_database(any_url)
    cfg = alembic_config()
    try:
        with db.engine.begin() as conn:
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, "base")
        assert not (TABLES & _tables(db))
        with db.engine.connect() as conn:
            assert MigrationContext.configure(conn).get_current_heads() == ()
        ensure_schema(db.engine)
        assert _tables(db) >= TABLES
        with db.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
    finally:
        db.dispose()


def test_unknown_revision_refuses_to_start(any_url: str) -> None:
    open_database(any_url).dispose()
    engine = make_engine(any_url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'f00dfeed9999'"))
    engine.dispose()
    with pytest.raises(SchemaError, match=r"f00dfeed9999.*not one this release knows"):
        open_database(any_url)


def test_our_tables_without_a_stamp_refuse_to_start(any_url: str) -> None:
    engine = make_engine(any_url)
    Base.metadata.create_all(engine)
    engine.dispose()
    with pytest.raises(SchemaError, match="no alembic_version stamp"):
        open_database(any_url)


def test_old_schema_without_upgrade_is_refused(any_url: str) -> None:
    with pytest.raises(SchemaError, match="alembic upgrade head"):
        open_database(any_url, upgrade=False)


def test_sqlite_folder_is_created(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "vts.sqlite3"
    open_database(f"sqlite:///{target}").dispose()
    assert target.is_file()


def test_plain_postgresql_url_uses_psycopg3() -> None:
    assert normalise_url("postgresql://u@h/db").drivername == "postgresql+psycopg"
    assert normalise_url("postgres://u@h/db").drivername == "postgresql+psycopg"
    assert normalise_url("sqlite:///x.db").drivername == "sqlite"


def test_unreachable_database_is_a_clear_error() -> None:
    # Port 1 on loopback: nothing listens, the connection is refused at once.
    with pytest.raises(DatabaseUnavailableError, match="cannot reach the database"):
        open_database("postgresql+psycopg://postgres@127.0.0.1:1/nothing")
