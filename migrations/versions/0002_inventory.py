"""inventory: demand models, orders, sales outcomes"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0002'
down_revision = '0001'


def upgrade() -> None:
    op.create_table('demand_models',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('reason', sa.String(length=20), nullable=False),
    sa.Column('artifact', sa.LargeBinary(), nullable=False),
    sa.Column('config', sa.JSON(), nullable=False),
    sa.Column('metrics', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_demand_models')),
    sa.UniqueConstraint('version', name=op.f('uq_demand_models_version'))
    )
    op.create_table('orders',
    sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True, nullable=False),
    sa.Column('event_id', sa.String(length=128), nullable=False),
    sa.Column('item', sa.String(length=100), nullable=False),
    sa.Column('store', sa.String(length=100), nullable=True),
    sa.Column('day', sa.Date(), nullable=False),
    sa.Column('inventory', sa.JSON(), nullable=False),
    sa.Column('planner', sa.String(length=20), nullable=False),
    sa.Column('model_version', sa.Integer(), nullable=True),
    sa.Column('forecast', sa.JSON(), nullable=False),
    sa.Column('order_quantity', sa.Integer(), nullable=False),
    sa.Column('expected', sa.JSON(), nullable=False),
    sa.Column('is_calibration', sa.Boolean(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_orders')),
    sa.UniqueConstraint('event_id', name=op.f('uq_orders_event_id'))
    )
    with op.batch_alter_table('orders', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_orders_item'), ['item'], unique=False)

    op.create_table('sales_outcomes',
    sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True, nullable=False),
    sa.Column('order_id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), nullable=False),
    sa.Column('demand', sa.Float(), nullable=False),
    sa.Column('sales', sa.Float(), nullable=False),
    sa.Column('waste', sa.Float(), nullable=False),
    sa.Column('stockouts', sa.Float(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['order_id'], ['orders.id'], name=op.f('fk_sales_outcomes_order_id_orders')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_sales_outcomes')),
    sa.UniqueConstraint('order_id', name=op.f('uq_sales_outcomes_order_id'))
    )


def downgrade() -> None:
    op.drop_table('sales_outcomes')
    with op.batch_alter_table('orders', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_orders_item'))

    op.drop_table('orders')
    op.drop_table('demand_models')
