"""Live verification: a claim column on the forecast log and one score row per verified point.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16

``forecast_log.scored_h`` counts the leading points of a forecast already verified (0..horizon_h);
a verifier claims points k+1..m with ``UPDATE ... SET scored_h = m WHERE id = :id AND
scored_h = k`` (atomic on SQLite and PostgreSQL), so however many replicas verify, each point is
scored once. ``forecast_scores`` holds the scores: the served method's and the constant-velocity
reference's from the same origin, with the forecast's ``issued_at`` copied for the interval query.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa

from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    with op.batch_alter_table("forecast_log") as batch:
        batch.add_column(sa.Column("scored_h", sa.Integer(), server_default="0", nullable=False))
    op.create_table(
        "forecast_scores",
        sa.Column("id", BigId, autoincrement=True, nullable=False),
        sa.Column("forecast_id", BigId, nullable=False),
        sa.Column("issued_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("method", sa.String(length=40), nullable=False),
        sa.Column("horizon_h", sa.Integer(), nullable=False),
        sa.Column("error_km", sa.Float(), nullable=False),
        sa.Column("radius90_km", sa.Float(), nullable=True),
        sa.Column("within_radius", sa.Boolean(), nullable=True),
        sa.Column("scored_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["forecast_id"],
            ["forecast_log.id"],
            name=op.f("fk_forecast_scores_forecast_id_forecast_log"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_forecast_scores")),
        sa.UniqueConstraint(
            "forecast_id", "horizon_h", "method", name=op.f("uq_forecast_scores_forecast_id")
        ),
    )
    op.create_index("ix_forecast_scores_issued_at", "forecast_scores", ["issued_at"])


def downgrade() -> None:
    op.drop_index("ix_forecast_scores_issued_at", table_name="forecast_scores")
    op.drop_table("forecast_scores")
    with op.batch_alter_table("forecast_log") as batch:
        batch.drop_column("scored_h")
