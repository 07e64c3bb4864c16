"""refit attempts: every refit that fit a candidate recalibrator, accepted or rejected, with
the version serving after it and its before/after calibration metrics"""

from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = "0011"
down_revision = "0010"


def upgrade() -> None:
    op.create_table(
        "refit_attempts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("policy_id", sa.Integer(), nullable=False),
        sa.Column("accepted", sa.Boolean(), nullable=False),
        sa.Column("model_version", sa.Integer(), nullable=False),
        sa.Column(
            "log_position", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False
        ),
        sa.Column("n_calibration", sa.Integer(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_refit_attempts_policy_id_policies")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_refit_attempts")),
    )
    with op.batch_alter_table("refit_attempts", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_refit_attempts_policy_id"), ["policy_id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("refit_attempts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_refit_attempts_policy_id"))
    op.drop_table("refit_attempts")
