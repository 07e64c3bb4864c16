"""quarantined rewards: a logged reward the model could not learn is kept, flagged and skipped"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0006'
down_revision = '0005'


def upgrade() -> None:
    op.add_column('rewards', sa.Column('quarantined', sa.String(length=300), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rewards') as batch:
        batch.drop_column('quarantined')
