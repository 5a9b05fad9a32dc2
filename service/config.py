"""Service settings: one pydantic-settings class read from ``VTS_*`` environment variables."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.core.uncertainty import RECALIBRATION_WINDOW

#: Repository root when running from a checkout (the committed model lives under it).
PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL_PATH = PROJECT_ROOT / "models" / "cnn_ppo_actor.onnx"
DEFAULT_DATABASE_URL = f"sqlite:///{PROJECT_ROOT / 'var' / 'vts.sqlite3'}"


class Settings(BaseSettings):
    """Every knob of the online service; units are in the names."""

    model_config = SettingsConfigDict(env_prefix="VTS_", extra="ignore", protected_namespaces=())

    redis_url: str | None = None
    """Redis URL for the shared window store; unset -> an in-process store (one process only)."""
    redis_key_prefix: str = "vts"
    """Prefix of every Redis key, so several deployments or tests can share one server."""
    redis_cluster: bool = False
    """``redis_url`` names a node of a Redis Cluster (the client discovers the others, and each
    multi-vessel script call keeps to one hash slot)."""
    database_url: str = DEFAULT_DATABASE_URL
    """SQLAlchemy URL: SQLite file by default, PostgreSQL in production."""
    model_path: Path = DEFAULT_MODEL_PATH
    """The ONNX actor; its JSON sidecar sits beside it."""
    window_s: int = 36_000
    """Reports kept per vessel, measured back from its latest report (10 h)."""
    window_resolution_s: int = Field(default=300, ge=1)
    """The window keeps the latest fix of each slot this long (bounds memory per vessel)."""
    vessel_ttl_s: int = 86_400
    """A vessel silent this long (server clock) is forgotten."""
    max_future_s: int = 300
    """Reports timestamped further than this ahead of the server clock are rejected."""
    max_batch_reports: int = Field(default=10_000, ge=1)
    """Most reports accepted in one batch request (413 above)."""
    max_body_bytes: int = 8 * 1024 * 1024
    """Largest request body accepted (413 above)."""
    ingest_slice_reports: int = Field(default=200, ge=1)
    """A batch is validated and stored this many reports at a time (one store round trip each),
    so a 10,000-report batch never holds the event loop for long: forecasts run in between.
    200 rather than 500: the p99 of single forecasts under ingest 0.76 x with one worker, ingest
    as fast (``reports/bench-ingest-slices/README.md``)."""
    workers: int = Field(default=1, ge=1)
    """Worker processes of ``vts serve`` (they share Redis; the in-process store allows 1)."""
    onnx_threads: int = 1
    """ONNX Runtime intra-op threads (one worker per process; scale by replicas)."""
    onnx_batch_threads: int = Field(default=0, ge=0)
    """Intra-op threads for model calls of 64 vessels or more (batch forecasts); 0: the CPUs
    this process may use, at most 4."""
    retry_after_s: int = 5
    """Retry-After sent with a 503 when the store is down."""
    cors_origins: list[str] = Field(default_factory=list)
    """Origins allowed by CORS; empty -> CORS off."""
    metrics_require_key: bool = False
    """Put /metrics behind an API key with the read scope."""
    forecast_log_retention_s: int = 7 * 86_400
    """How long logged forecasts are kept."""
    verification_interval_s: float = Field(default=1.0, ge=0)
    """Seconds between live-verification cycles (:mod:`service.verification`); 0 turns the
    scoring of logged forecasts off on this replica."""
    radius_recalibration_window: int = Field(default=RECALIBRATION_WINDOW, ge=0)
    """Most recent verified points per horizon the live recalibration of ``radius90_km`` reads
    (:mod:`service.recalibration`); 0 serves the model sidecar's radii unchanged."""
    log_level: str = "INFO"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read once from the environment."""
    return Settings()
