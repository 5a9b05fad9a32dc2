"""Live recalibration of radius90_km: one multiplier per model and horizon.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16

``radius_recalibration`` holds, per loaded model (``model_registry.id``) and horizon, the log of
the multiplier the service scales its sidecar radii by (adaptive conformal inference on the live
verification, :mod:`service.recalibration`), with the verified points behind it. The verifier
that claims a forecast's points updates it in the same transaction, so each point moves it once
however many replicas run, and it survives restarts.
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
    op.create_table(
        "radius_recalibration",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("horizon_h", sa.Integer(), nullable=False),
        sa.Column("log_multiplier", sa.Float(), nullable=False),
        sa.Column("scored", sa.BigInteger(), nullable=False),
        sa.Column("missed", sa.BigInteger(), nullable=False),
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
