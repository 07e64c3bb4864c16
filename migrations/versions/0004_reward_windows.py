"""reward windows: settled decisions, reward sources, reward messages, publish versions"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0004'
down_revision = '0003'

BigIntKey = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.add_column('decisions', sa.Column('settled', sa.Boolean(), nullable=True))
    op.create_index(
        'ix_decisions_unsettled', 'decisions', ['policy_id', 'created_at'], unique=False,
        postgresql_where=sa.text('settled = false'), sqlite_where=sa.text('settled = 0'),
    )
    op.add_column(
        'rewards',
        sa.Column('source', sa.String(length=10), server_default='webhook', nullable=False),
    )
    op.create_table('reward_messages',
    sa.Column('id', BigIntKey, autoincrement=True, nullable=False),
    sa.Column('decision_id', BigIntKey, nullable=False),
    sa.Column('policy_id', sa.Integer(), nullable=False),
    sa.Column('reward_key', sa.String(length=128), nullable=False),
    sa.Column('reward', sa.Float(), nullable=False),
    sa.Column('kind', sa.String(length=10), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['decision_id'], ['decisions.id'], name=op.f('fk_reward_messages_decision_id_decisions')),
    sa.ForeignKeyConstraint(['policy_id'], ['policies.id'], name=op.f('fk_reward_messages_policy_id_policies')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_reward_messages')),
    sa.UniqueConstraint('decision_id', 'reward_key', name=op.f('uq_reward_messages_decision_id')),
    )
    op.create_index(op.f('ix_reward_messages_decision_id'), 'reward_messages', ['decision_id'], unique=False)
    op.create_index(op.f('ix_reward_messages_policy_id'), 'reward_messages', ['policy_id'], unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_reward_messages_policy_id'), table_name='reward_messages')
    op.drop_index(op.f('ix_reward_messages_decision_id'), table_name='reward_messages')
    op.drop_table('reward_messages')
    with op.batch_alter_table('rewards') as batch:
        batch.drop_column('source')
    op.drop_index('ix_decisions_unsettled', table_name='decisions')
    with op.batch_alter_table('decisions') as batch:
        batch.drop_column('settled')
