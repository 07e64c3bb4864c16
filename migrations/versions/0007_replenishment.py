"""replenishment rules: an order's pipeline, the rules it was planned under and its batch"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0007'
down_revision = '0006'


def upgrade() -> None:
    op.add_column('orders', sa.Column('pipeline', sa.JSON(), nullable=True))
    op.add_column('orders', sa.Column('parameters', sa.JSON(), nullable=True))
    op.add_column('orders', sa.Column('batch_id', sa.String(length=128), nullable=True))
    op.create_index(op.f('ix_orders_batch_id'), 'orders', ['batch_id'], unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_orders_batch_id'), table_name='orders')
    with op.batch_alter_table('orders') as batch:
        batch.drop_column('batch_id')
        batch.drop_column('parameters')
        batch.drop_column('pipeline')
