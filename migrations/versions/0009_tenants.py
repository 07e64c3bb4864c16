"""tenants: event ids unique per policy (decisions) and per store (orders), the request a
decision answered (its fingerprint, for safe retries), inventory grants on API keys, and model
versions that share an earlier version's blobs
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0009'
down_revision = '0008'


def upgrade() -> None:
    with op.batch_alter_table('decisions') as batch:
        batch.drop_constraint('uq_decisions_event_id', type_='unique')
        batch.add_column(sa.Column('request_sha', sa.String(length=64), nullable=True))
        # event_id first: the one index also serves look-ups by the id alone (across policies)
        batch.create_unique_constraint('uq_decisions_event_policy', ['event_id', 'policy_id'])
    with op.batch_alter_table('orders') as batch:
        batch.drop_constraint('uq_orders_event_id', type_='unique')
        batch.add_column(
            sa.Column('scope', sa.String(length=100), nullable=False, server_default='')
        )
        batch.create_unique_constraint('uq_orders_event_scope', ['event_id', 'scope'])
    op.execute("UPDATE orders SET scope = store WHERE store IS NOT NULL")
    with op.batch_alter_table('api_keys') as batch:
        batch.add_column(
            sa.Column('inventory', sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch.add_column(sa.Column('stores', sa.JSON(), nullable=True))
    # a key made before grants existed kept inventory access exactly when it was not limited
    # to policies; it keeps it
    op.execute("UPDATE api_keys SET inventory = true WHERE policies IS NULL")
    op.execute("UPDATE api_keys SET inventory = true WHERE CAST(policies AS TEXT) = 'null'")
    op.add_column('model_versions', sa.Column('blob_version', sa.Integer(), nullable=True))


def downgrade() -> None:
    bind = op.get_bind()
    for table, scope in (('decisions', 'policy_id'), ('orders', 'scope')):
        shared = bind.execute(sa.text(
            f"SELECT event_id FROM {table} GROUP BY event_id HAVING count(DISTINCT {scope}) > 1 "
            "LIMIT 1"
        )).scalar()
        if shared is not None:
            raise RuntimeError(
                f"cannot downgrade below 0009: event id {shared!r} is used in several "
                f"{'policies' if table == 'decisions' else 'stores'} of table {table}, which "
                "0008 required to be unique"
            )
    # a version that shares another's blobs gets its own copy (0008 knows no pointers)
    op.execute(
        "UPDATE model_versions SET "
        "state = (SELECT h.state FROM model_versions h WHERE h.policy_id = "
        "model_versions.policy_id AND h.version = model_versions.blob_version), "
        "recalibrator = (SELECT h.recalibrator FROM model_versions h WHERE h.policy_id = "
        "model_versions.policy_id AND h.version = model_versions.blob_version) "
        "WHERE blob_version IS NOT NULL"
    )
    with op.batch_alter_table('model_versions') as batch:
        batch.drop_column('blob_version')
    with op.batch_alter_table('api_keys') as batch:
        batch.drop_column('stores')
        batch.drop_column('inventory')
    with op.batch_alter_table('orders') as batch:
        batch.drop_constraint('uq_orders_event_scope', type_='unique')
        batch.drop_column('scope')
        batch.create_unique_constraint('uq_orders_event_id', ['event_id'])
    with op.batch_alter_table('decisions') as batch:
        batch.drop_constraint('uq_decisions_event_policy', type_='unique')
        batch.drop_column('request_sha')
        batch.create_unique_constraint('uq_decisions_event_id', ['event_id'])
