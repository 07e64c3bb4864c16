"""refit attempts: every refit that fit a candidate recalibrator, accepted or rejected, with
the version serving after it and its before/after calibration metrics. The refits stored
before as model versions (reason ``refit``) become accepted attempts (rejected ones were not
kept anywhere before)."""

from __future__ import annotations

import json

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
    columns = ("policy_id", "version", "log_position", "n_calibration")
    versions = sa.table(
        "model_versions",
        *(sa.column(c) for c in columns),
        sa.column("created_at", sa.DateTime(timezone=True)),
        sa.column("reason", sa.String()),
        sa.column("metrics", sa.JSON()),
        sa.column("id", sa.Integer()),
    )
    attempts = sa.table(
        "refit_attempts",
        *(sa.column(c) for c in ("policy_id", "model_version", "log_position", "n_calibration")),
        sa.column("accepted", sa.Boolean()),
        sa.column("metrics", sa.JSON()),
        sa.column("created_at", sa.DateTime(timezone=True)),
    )
    bind = op.get_bind()
    refits = bind.execute(
        sa.select(versions).where(versions.c.reason == "refit").order_by(versions.c.id)
    ).all()
    rows = [
        {
            "policy_id": r.policy_id, "model_version": r.version, "accepted": True,
            "log_position": r.log_position, "n_calibration": r.n_calibration,
            "metrics": json.loads(r.metrics) if isinstance(r.metrics, str) else r.metrics,
            "created_at": r.created_at,
        }  # fmt: skip
        for r in refits
    ]
    if rows:
        bind.execute(attempts.insert(), rows)


def downgrade() -> None:
    with op.batch_alter_table("refit_attempts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_refit_attempts_policy_id"))
    op.drop_table("refit_attempts")
