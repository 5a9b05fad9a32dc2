"""Typed ORM tables (SQLAlchemy 2 ``Mapped[...]``); the Alembic migrations build the same schema."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: Constraint names fixed by convention, so migrations on SQLite and PostgreSQL agree.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

#: Scopes an API key can carry.
SCOPES = ("ingest", "read")


class UtcDateTime(TypeDecorator[datetime]):
    """An aware UTC datetime on every backend (SQLite stores naive values: UTC is assumed)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Refuse naive datetimes; store UTC (naive on SQLite, aware on PostgreSQL)."""
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column; attach tzinfo=UTC")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Return an aware UTC datetime."""
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


#: 64-bit ids on PostgreSQL; INTEGER on SQLite so that the primary key is the rowid.
BigId = BigInteger().with_variant(Integer(), "sqlite")


class Base(DeclarativeBase):
    """Declarative root; its metadata is what Alembic compares migrations against."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UtcDateTime(),
        dict[str, Any]: JSON(),
    }


class ModelRecord(Base):
    """One model file the service has loaded, identified by the sha256 of its ONNX bytes."""

    __tablename__ = "model_registry"
    __table_args__ = (UniqueConstraint("onnx_sha256"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64))
    """Model family from the sidecar (``cnn-ppo``)."""
    version: Mapped[str] = mapped_column(String(128))
    """The sidecar's version string."""
    onnx_sha256: Mapped[str] = mapped_column(String(64))
    """Hex sha256 of the ONNX file, verified against the sidecar before the record is written."""
    card: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The whole JSON sidecar (feature configuration, action, opset, training data hash...)."""
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The sidecar's evaluation metrics."""
    first_loaded_at: Mapped[datetime]
    """When any service process first loaded this file."""
    last_loaded_at: Mapped[datetime]
    """When a service process last loaded this file."""
    load_count: Mapped[int] = mapped_column(Integer, default=1)
    """How many process starts have loaded it."""


class ForecastLogEntry(Base):
    """One forecast as it was served, kept for ``forecast_log_retention_s``."""

    __tablename__ = "forecast_log"
    __table_args__ = (
        Index("ix_forecast_log_mmsi_origin_time", "mmsi", "origin_time"),
        Index("ix_forecast_log_issued_at", "issued_at"),
        # The forecasts still being verified (migration 0004): what the verifier reads.
        Index(
            "ix_forecast_log_pending",
            "mmsi",
            "scored_h",
            "origin_time",
            sqlite_where=text("scored_h < horizon_h"),
            postgresql_where=text("scored_h < horizon_h"),
        ),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    mmsi: Mapped[int] = mapped_column(BigInteger)
    origin_time: Mapped[datetime]
    """Timestamp of the vessel's latest accepted report the forecast starts from (vessel time)."""
    origin_lat: Mapped[float] = mapped_column(Float)
    """Degrees WGS84."""
    origin_lon: Mapped[float] = mapped_column(Float)
    """Degrees WGS84."""
    horizon_h: Mapped[int] = mapped_column(Integer)
    """Number of hourly points."""
    points: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    """``[{"horizon_h", "timestamp", "lat", "lon", "radius90_km"}, ...]`` exactly as served."""
    method: Mapped[str] = mapped_column(String(32))
    """``cnn-ppo`` or the named fallback."""
    model_version: Mapped[str | None] = mapped_column(String(128))
    model_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_registry.id", ondelete="SET NULL")
    )
    """The registry record of the model loaded when it was issued (also for fallbacks)."""
    history_h: Mapped[float] = mapped_column(Float)
    """Continuous history behind the forecast, hours."""
    issued_at: Mapped[datetime]
    """Server clock when the forecast was computed; retention is measured on it."""
    scored_h: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Leading points already verified (0..horizon_h); claimed atomically by the verifier."""
    radius_multiplier: Mapped[list[float] | None] = mapped_column(JSON)
    """Per point, the live recalibration's factor its ``radius90_km`` was served with (None:
    the sidecar's radii)."""


class ForecastScore(Base):
    """One verified forecast point: its error against the track that came true, once."""

    __tablename__ = "forecast_scores"
    __table_args__ = (
        UniqueConstraint("forecast_id", "horizon_h", "method"),
        Index("ix_forecast_scores_issued_at", "issued_at"),
        Index("ix_forecast_scores_model_id_horizon_h_id", "model_id", "horizon_h", "id"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    forecast_id: Mapped[int] = mapped_column(
        BigId, ForeignKey("forecast_log.id", ondelete="CASCADE")
    )
    issued_at: Mapped[datetime]
    """The forecast's ``issued_at`` (server clock), copied for the interval query."""
    method: Mapped[str] = mapped_column(String(40))
    """The served method, or ``constant-velocity-reference`` from the same origin."""
    horizon_h: Mapped[int] = mapped_column(Integer)
    error_km: Mapped[float] = mapped_column(Float)
    """Haversine distance from the point to the track interpolated at the point's time."""
    radius90_km: Mapped[float | None] = mapped_column(Float)
    """As served (None for the reference and for entries logged without one)."""
    within_radius: Mapped[bool | None] = mapped_column(Boolean)
    """``error_km <= radius90_km`` (None without a radius)."""
    radius_ratio: Mapped[float | None] = mapped_column(Float)
    """``error_km`` over the sidecar's radius (the served one divided by its multiplier): the
    live recalibration's score (None without a radius)."""
    model_id: Mapped[int | None] = mapped_column(Integer)
    """The forecast's ``model_id`` (copied for the recalibration's window query)."""
    scored_at: Mapped[datetime]
    """Server clock when it was scored."""


class RadiusRecalibration(Base):
    """The live recalibration of one model's ``radius90_km`` at one horizon
    (:mod:`service.recalibration`): the multiplier its sidecar radii are served with."""

    __tablename__ = "radius_recalibration"

    model_id: Mapped[int] = mapped_column(
        ForeignKey("model_registry.id", ondelete="CASCADE"), primary_key=True
    )
    """The registry record of the model whose sidecar radii are scaled."""
    horizon_h: Mapped[int] = mapped_column(Integer, primary_key=True)
    multiplier: Mapped[float] = mapped_column(Float)
    """The conformal quantile of error / sidecar radius over the window (1: too few points)."""
    window_n: Mapped[int] = mapped_column(Integer)
    """Verified points it was computed from (the most recent, up to the window)."""
    sidecar_coverage: Mapped[float | None] = mapped_column(Float)
    """Share of those points within the sidecar's own radius (None without points)."""
    updated_at: Mapped[datetime]
    """Server clock when it was computed."""


class ApiKey(Base):
    """An API key: only the sha256 of the token is stored, never the token."""

    __tablename__ = "api_keys"
    __table_args__ = (UniqueConstraint("key_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_id: Mapped[str] = mapped_column(String(32))
    """Public identifier, also embedded in the token (``vts_<key_id>_<secret>``)."""
    key_sha256: Mapped[str] = mapped_column(String(64))
    """Hex sha256 of the whole token."""
    name: Mapped[str] = mapped_column(String(128))
    """Who holds it (a console, a feeder)."""
    scopes: Mapped[str] = mapped_column(String(64))
    """Comma-separated subset of ``SCOPES``."""
    created_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]

    @property
    def scope_set(self) -> frozenset[str]:
        """The scopes as a set."""
        return frozenset(s for s in self.scopes.split(",") if s)
