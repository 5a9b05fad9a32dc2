"""A partial index of the forecasts still being verified.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-25

The verifier asks every second, for the vessels that reported, when their next logged point
falls due and which forecasts have points due (``service.db.repository.next_due_by_vessel``,
``pending_forecasts``). Through the (mmsi, origin_time) index those queries read every forecast
the log holds for those vessels, verified or not: with the log's 7 days of retention that grows
until the verifier holds the service up. ``ix_forecast_log_pending`` holds only the forecasts
with points not yet verified (``scored_h < horizon_h``), by vessel, points verified and
origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa

from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

PENDING = sa.text("scored_h < horizon_h")


def upgrade() -> None:
    op.create_index(
        "ix_forecast_log_pending",
        "forecast_log",
        ["mmsi", "scored_h", "origin_time"],
        sqlite_where=PENDING,
        postgresql_where=PENDING,
    )


def downgrade() -> None:
    op.drop_index("ix_forecast_log_pending", table_name="forecast_log")
