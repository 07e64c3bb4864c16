"""quarantined rewards: a logged reward the model could not learn is kept, flagged and skipped

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 18:00:00
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column('rewards', sa.Column('quarantined', sa.String(length=300), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rewards') as batch:
        batch.drop_column('quarantined')
