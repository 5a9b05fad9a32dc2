"""The repository layer: plain keyword-only functions over a session; callers own the transaction.

Every function takes the :class:`~sqlalchemy.orm.Session` of a ``Database.session()`` block and
flushes what it writes, so the caller's block commits it (or rolls it back) as one unit.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import case, delete, func, insert, select, update
from sqlalchemy.orm import Session

from service.core.ais import MAX_HORIZON_H, STEP_S
from service.core.model_card import ModelCard, sha256_file
from service.db.models import (
    SCOPES,
    ApiKey,
    Base,
    ForecastLogEntry,
    ForecastScore,
    ModelRecord,
    RadiusRecalibration,
)
from service.errors import ModelError

# --- model registry -------------------------------------------------------------------------


def verify_model_file(*, onnx_path: Path, card: ModelCard) -> str:
    """Hex sha256 of ``onnx_path``; ModelError when it differs from the sidecar's hash."""
    if not onnx_path.is_file():
        raise ModelError(f"model file {onnx_path} does not exist")
    digest = sha256_file(onnx_path)
    if digest != card.onnx_sha256:
        raise ModelError(
            f"model file {onnx_path} has sha256 {digest} but its sidecar says "
            f"{card.onnx_sha256}: the file and its sidecar do not belong together; re-export"
        )
    return digest


def model_with_digest(session: Session, digest: str) -> ModelRecord | None:
    """The registry row of the ONNX file with this sha256, if one was recorded."""
    return session.scalars(select(ModelRecord).where(ModelRecord.onnx_sha256 == digest)).first()


def record_model_load(
    session: Session, *, onnx_path: Path, card: ModelCard, now: datetime
) -> ModelRecord:
    """Verify the file against its sidecar and record the load; returns the registry row.

    The same file loaded again (same sha256) updates ``last_loaded_at`` and ``load_count``.
    """
    digest = verify_model_file(onnx_path=onnx_path, card=card)
    record = model_with_digest(session, digest)
    card_json: dict[str, Any] = card.model_dump(mode="json")
    if record is None:
        record = ModelRecord(
            name=card.name,
            version=card.version,
            onnx_sha256=digest,
            card=card_json,
            metrics=card_json.get("metrics", {}),
            first_loaded_at=now,
            last_loaded_at=now,
            load_count=1,
        )
        session.add(record)
    else:
        record.last_loaded_at = now
        record.load_count += 1
        record.card = card_json
        record.metrics = card_json.get("metrics", {})
    session.flush()
    return record


def list_models(session: Session) -> list[ModelRecord]:
    """Every recorded model, most recently loaded first."""
    return list(session.scalars(select(ModelRecord).order_by(ModelRecord.last_loaded_at.desc())))


# --- forecast log ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ForecastRecord:
    """A served forecast, as the log stores it (plain data, built on the request path)."""

    mmsi: int
    origin_time: datetime
    origin_lat: float
    """Degrees."""
    origin_lon: float
    """Degrees."""
    points: tuple[dict[str, Any], ...]
    """``{"horizon_h", "timestamp" (RFC 3339), "lat", "lon", "radius90_km"}`` per hour, as
    served."""
    method: str
    model_version: str | None
    history_h: float
    """Hours of continuous history behind it."""
    issued_at: datetime
    """Server clock when it was computed."""
    model_id: int | None = None
    radius_multiplier: tuple[float, ...] | None = None
    """Per point, the live recalibration's factor of its ``radius90_km`` (None: unscaled)."""


def insert_forecasts(session: Session, *, records: Sequence[ForecastRecord]) -> int:
    """Insert a batch with one multi-row statement; returns the number written."""
    if not records:
        return 0
    rows = [
        {
            "mmsi": r.mmsi,
            "origin_time": r.origin_time,
            "origin_lat": r.origin_lat,
            "origin_lon": r.origin_lon,
            "horizon_h": len(r.points),
            "points": list(r.points),
            "method": r.method,
            "model_version": r.model_version,
            "model_id": r.model_id,
            "radius_multiplier": None if r.radius_multiplier is None else list(r.radius_multiplier),
            "history_h": r.history_h,
            "issued_at": r.issued_at,
        }
        for r in records
    ]
    session.execute(insert(ForecastLogEntry), rows)
    return len(rows)


def forecasts_for_vessel(
    session: Session,
    *,
    mmsi: int,
    since: datetime,
    until: datetime | None = None,
    limit: int = 100,
) -> list[ForecastLogEntry]:
    """Logged forecasts of one vessel with origin time in ``[since, until)``, oldest first.

    Uses the (mmsi, origin_time) index; ties on origin time come in the order they were issued.
    """
    query = select(ForecastLogEntry).where(
        ForecastLogEntry.mmsi == mmsi, ForecastLogEntry.origin_time >= since
    )
    if until is not None:
        query = query.where(ForecastLogEntry.origin_time < until)
    query = query.order_by(ForecastLogEntry.origin_time, ForecastLogEntry.id).limit(limit)
    return list(session.scalars(query))


def count_forecasts(session: Session) -> int:
    """Rows in the forecast log."""
    return int(session.scalar(select(func.count()).select_from(ForecastLogEntry)) or 0)


def delete_forecasts_before(session: Session, *, cutoff: datetime) -> int:
    """Retention: delete every entry issued before ``cutoff`` (and its scores); returns how many
    entries went."""
    session.execute(delete(ForecastScore).where(ForecastScore.issued_at < cutoff))
    result = session.execute(delete(ForecastLogEntry).where(ForecastLogEntry.issued_at < cutoff))
    return int(getattr(result, "rowcount", 0) or 0)


# --- verification ---------------------------------------------------------------------------


def pending_forecasts(
    session: Session,
    *,
    mmsis: Sequence[int],
    due_by: datetime | None = None,
    limit: int = 50_000,
) -> list[ForecastLogEntry]:
    """Logged forecasts of ``mmsis`` with points not yet verified, oldest first (the partial
    index of the pending forecasts); ``due_by``: only those whose next point (point ``k`` is
    ``k`` hours after the origin) is at or before it, so the verifier reads the forecasts it can
    score, not the hours of them still waiting for their next point."""
    if not mmsis:
        return []
    query = (
        select(ForecastLogEntry)
        .where(
            ForecastLogEntry.mmsi.in_(list(mmsis)),
            ForecastLogEntry.scored_h < ForecastLogEntry.horizon_h,
        )
        .order_by(ForecastLogEntry.origin_time, ForecastLogEntry.id)
        .limit(limit)
    )
    if due_by is None:
        return list(session.scalars(query))
    # One query per points-verified count k (next point k + 1 hours after the origin), each a
    # range of the partial index (mmsi, scored_h, origin_time); an OR of the four would let
    # the database read the vessels' whole log through the (mmsi, origin_time) index.
    out: list[ForecastLogEntry] = []
    for k in range(MAX_HORIZON_H):
        due_origin = due_by - timedelta(seconds=STEP_S * (k + 1))
        part = query.where(
            ForecastLogEntry.scored_h == k, ForecastLogEntry.origin_time <= due_origin
        )
        out += session.scalars(part)
    out.sort(key=lambda e: (e.origin_time, e.id))
    return out[:limit]


def next_due_by_vessel(session: Session, *, mmsis: Sequence[int]) -> dict[int, float]:
    """Per vessel of ``mmsis`` with a forecast not yet fully verified, the earliest time (epoch
    s) at which one of its forecasts' next points falls due (point ``k`` of a forecast is ``k``
    hours after its origin)."""
    if not mmsis:
        return {}
    # The earliest origin per (vessel, points verified): at most horizon_h rows per vessel
    # instead of one per pending forecast (a vessel asked about often has hours of them).
    query = (
        select(
            ForecastLogEntry.mmsi,
            func.min(ForecastLogEntry.origin_time),
            ForecastLogEntry.scored_h,
        )
        .where(
            ForecastLogEntry.mmsi.in_(list(mmsis)),
            ForecastLogEntry.scored_h < ForecastLogEntry.horizon_h,
        )
        .group_by(ForecastLogEntry.mmsi, ForecastLogEntry.scored_h)
    )
    out: dict[int, float] = {}
    for mmsi, origin, scored_h in session.execute(query):
        aware = origin if origin.tzinfo is not None else origin.replace(tzinfo=UTC)
        due = aware.timestamp() + STEP_S * (int(scored_h) + 1)
        m = int(mmsi)
        out[m] = min(due, out.get(m, due))
    return out


def claim_many(session: Session, *, claims: Sequence[tuple[int, int, int]]) -> set[int]:
    """Claim points ``k+1 .. m`` of forecasts for scoring, given as ``(forecast_id, k, m)``: an
    atomic compare-and-set on ``scored_h``, one ``UPDATE ... WHERE id IN (...) AND scored_h = k
    RETURNING id`` per distinct ``(k, m)``; returns the ids this session claimed (the others
    another verifier claimed first)."""
    groups: dict[tuple[int, int], list[int]] = {}
    for forecast_id, scored_h, through_h in claims:
        groups.setdefault((scored_h, through_h), []).append(forecast_id)
    table = Base.metadata.tables[ForecastLogEntry.__tablename__]
    won: set[int] = set()
    for (scored_h, through_h), ids in groups.items():
        for lo in range(0, len(ids), 1000):
            result = session.execute(
                update(table)
                .where(table.c.id.in_(ids[lo : lo + 1000]), table.c.scored_h == scored_h)
                .values(scored_h=through_h)
                .returning(table.c.id)
            )
            won.update(int(i) for i in result.scalars())
    return won


def insert_scores(session: Session, *, rows: Sequence[dict[str, Any]]) -> int:
    """Insert score rows (:class:`ForecastScore` columns as dicts) with one executemany;
    returns how many."""
    if rows:
        session.execute(insert(Base.metadata.tables[ForecastScore.__tablename__]), list(rows))
    return len(rows)


# --- live recalibration of radius90_km ------------------------------------------------------


def recent_ratios(
    session: Session, *, model_id: int, horizon_h: int, methods: Sequence[str], limit: int
) -> list[float]:
    """The ``radius_ratio`` of the ``limit`` most recently scored points of ``model_id``'s
    forecasts at ``horizon_h`` by one of ``methods`` (the (model_id, horizon_h, id) index)."""
    query = (
        select(ForecastScore.radius_ratio)
        .where(
            ForecastScore.model_id == model_id,
            ForecastScore.horizon_h == horizon_h,
            ForecastScore.method.in_(list(methods)),
            ForecastScore.radius_ratio.is_not(None),
        )
        .order_by(ForecastScore.id.desc())
        .limit(limit)
    )
    return [float(r) for r in session.scalars(query) if r is not None]


def lock_recalibration(session: Session, *, model_id: int, horizon_h: int, now: datetime) -> None:
    """Hold the multiplier row of ``(model_id, horizon_h)`` until the transaction ends (created
    at 1 if missing), so that verifiers recompute it one at a time and the last one reads every
    score committed before it (PostgreSQL ``SELECT ... FOR UPDATE``; SQLite serialises writers
    anyway). Take the rows in a fixed order (by horizon) to rule out deadlocks."""
    table = Base.metadata.tables[RadiusRecalibration.__tablename__]
    row = {
        "model_id": model_id,
        "horizon_h": horizon_h,
        "multiplier": 1.0,
        "window_n": 0,
        "sidecar_coverage": None,
        "updated_at": now,
    }
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        from sqlalchemy.dialects import postgresql

        session.execute(postgresql.insert(table).values(row).on_conflict_do_nothing())
    elif dialect == "sqlite":
        from sqlalchemy.dialects import sqlite

        session.execute(sqlite.insert(table).values(row).on_conflict_do_nothing())
    else:  # pragma: no cover - the service supports SQLite and PostgreSQL
        raise ValueError(f"unsupported database dialect {dialect!r}")
    session.execute(
        select(table.c.multiplier)
        .where(table.c.model_id == model_id, table.c.horizon_h == horizon_h)
        .with_for_update()
    )


def save_recalibration(
    session: Session,
    *,
    model_id: int,
    horizon_h: int,
    multiplier: float,
    window_n: int,
    sidecar_coverage: float | None,
    now: datetime,
) -> None:
    """Write the multiplier row of ``(model_id, horizon_h)`` (held by
    :func:`lock_recalibration`)."""
    table = Base.metadata.tables[RadiusRecalibration.__tablename__]
    session.execute(
        update(table)
        .where(table.c.model_id == model_id, table.c.horizon_h == horizon_h)
        .values(
            multiplier=multiplier,
            window_n=window_n,
            sidecar_coverage=sidecar_coverage,
            updated_at=now,
        )
    )


def recalibration_rows(session: Session, *, model_id: int) -> list[RadiusRecalibration]:
    """The multiplier rows of ``model_id``, by horizon."""
    query = (
        select(RadiusRecalibration)
        .where(RadiusRecalibration.model_id == model_id)
        .order_by(RadiusRecalibration.horizon_h)
    )
    return list(session.scalars(query))


@dataclass(frozen=True)
class ScoreSummary:
    """Aggregates of the scores of one method at one horizon."""

    method: str
    horizon_h: int
    n: int
    sum_sq_km2: float
    sum_abs_km: float
    n_with_radius: int
    n_within: int


def score_summaries(session: Session, *, since: datetime, until: datetime) -> list[ScoreSummary]:
    """Per (method, horizon) counts and sums of the scores of forecasts issued in
    ``[since, until)``, computed by the database (one GROUP BY over the issued_at index)."""
    query = (
        select(
            ForecastScore.method,
            ForecastScore.horizon_h,
            func.count(),
            func.sum(ForecastScore.error_km * ForecastScore.error_km),
            func.sum(ForecastScore.error_km),
            func.count(ForecastScore.within_radius),
            func.sum(case((ForecastScore.within_radius.is_(True), 1), else_=0)),
        )
        .where(ForecastScore.issued_at >= since, ForecastScore.issued_at < until)
        .group_by(ForecastScore.method, ForecastScore.horizon_h)
        .order_by(ForecastScore.method, ForecastScore.horizon_h)
    )
    return [
        ScoreSummary(
            method=str(m),
            horizon_h=int(h),
            n=int(n),
            sum_sq_km2=float(sq or 0.0),
            sum_abs_km=float(ab or 0.0),
            n_with_radius=int(nr or 0),
            n_within=int(nw or 0),
        )
        for m, h, n, sq, ab, nr, nw in session.execute(query)
    ]


# --- API keys -------------------------------------------------------------------------------


def normalise_scopes(scopes: Iterable[str]) -> str:
    """Validate and store scopes canonically (``"ingest,read"``)."""
    wanted = {s.strip() for s in scopes if s.strip()}
    unknown = wanted - set(SCOPES)
    if unknown or not wanted:
        raise ValueError(
            f"scopes must be a non-empty subset of {', '.join(SCOPES)}; got {sorted(wanted)}"
        )
    return ",".join(s for s in SCOPES if s in wanted)


def create_api_key(
    session: Session,
    *,
    key_id: str,
    key_sha256: str,
    name: str,
    scopes: Iterable[str],
    now: datetime,
) -> ApiKey:
    """Store a new key by its public id and the sha256 of its token (never the token)."""
    key = ApiKey(
        key_id=key_id,
        key_sha256=key_sha256,
        name=name,
        scopes=normalise_scopes(scopes),
        created_at=now,
        revoked_at=None,
    )
    session.add(key)
    session.flush()
    return key


def list_api_keys(session: Session) -> list[ApiKey]:
    """Every key, revoked ones included, oldest first."""
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))


def get_api_key(session: Session, *, key_id: str) -> ApiKey | None:
    """The key with this public id, if any."""
    return session.scalars(select(ApiKey).where(ApiKey.key_id == key_id)).first()


def revoke_api_key(session: Session, *, key_id: str, now: datetime) -> bool:
    """Revoke a key; False when no such key exists. Revoking twice keeps the first time."""
    key = get_api_key(session, key_id=key_id)
    if key is None:
        return False
    if key.revoked_at is None:
        key.revoked_at = now
        session.flush()
    return True
