"""propensities: each decision's probability and eligible arms; offline evaluations"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0008'
down_revision = '0007'


def upgrade() -> None:
    op.add_column('decisions', sa.Column('probability', sa.Float(), nullable=True))
    op.add_column('decisions', sa.Column('eligible', sa.JSON(), nullable=True))
    op.add_column('decisions', sa.Column('probabilities', sa.JSON(), nullable=True))
    op.create_table(
        'evaluations',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('policy_id', sa.Integer(), nullable=False),
        sa.Column('status', sa.String(length=10), nullable=False),
        sa.Column('request', sa.JSON(), nullable=False),
        sa.Column('result', sa.JSON(), nullable=True),
        sa.Column('error', sa.String(length=1000), nullable=True),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
        sa.Column('claim', sa.String(length=36), nullable=True),
        sa.Column('heartbeat_at', sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(['policy_id'], ['policies.id']),
        sa.PrimaryKeyConstraint('id'),
    )
    op.create_index(op.f('ix_evaluations_policy_id'), 'evaluations', ['policy_id'], unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_evaluations_policy_id'), table_name='evaluations')
    op.drop_table('evaluations')
    with op.batch_alter_table('decisions') as batch:
        batch.drop_column('probabilities')
        batch.drop_column('eligible')
        batch.drop_column('probability')
