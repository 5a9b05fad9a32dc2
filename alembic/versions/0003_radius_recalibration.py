"""Live recalibration of radius90_km: the multiplier per model and horizon, and what it reads.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16

- ``forecast_log.radius_multiplier``: per point, the factor the live recalibration scaled the
  sidecar's radius by when the forecast was served (null: unscaled);
- ``forecast_scores.radius_ratio``: the point's error over the sidecar's radius (served radius /
  its multiplier), and ``forecast_scores.model_id`` (the forecast's), indexed with the horizon
  for the recalibration's query of the most recent ratios;
- ``radius_recalibration``: per loaded model (``model_registry.id``) and horizon, the multiplier
  new forecasts are served with (:mod:`service.recalibration`), recomputed by the verifier that
  scored new points, in the same transaction.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa

from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("forecast_log") as batch:
        batch.add_column(sa.Column("radius_multiplier", sa.JSON(), nullable=True))
    with op.batch_alter_table("forecast_scores") as batch:
        batch.add_column(sa.Column("radius_ratio", sa.Float(), nullable=True))
        batch.add_column(sa.Column("model_id", sa.Integer(), nullable=True))
    op.create_index(
        "ix_forecast_scores_model_id_horizon_h_id",
        "forecast_scores",
        ["model_id", "horizon_h", "id"],
    )
    op.create_table(
        "radius_recalibration",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("horizon_h", sa.Integer(), nullable=False),
        sa.Column("multiplier", sa.Float(), nullable=False),
        sa.Column("window_n", sa.Integer(), nullable=False),
        sa.Column("sidecar_coverage", sa.Float(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["model_id"],
            ["model_registry.id"],
            name=op.f("fk_radius_recalibration_model_id_model_registry"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("model_id", "horizon_h", name=op.f("pk_radius_recalibration")),
    )


def downgrade() -> None:
    op.drop_table("radius_recalibration")
    op.drop_index("ix_forecast_scores_model_id_horizon_h_id", table_name="forecast_scores")
    with op.batch_alter_table("forecast_scores") as batch:
        batch.drop_column("model_id")
        batch.drop_column("radius_ratio")
    with op.batch_alter_table("forecast_log") as batch:
        batch.drop_column("radius_multiplier")
