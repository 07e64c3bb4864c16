"""explicit parameters: a policy stored before ``estimate_noise`` and ``calibration_fraction``
existed was read with False and 0.0 for them (whatever its algorithm); they are written into
its stored parameters, so the reader fills in nothing. Downgrading leaves them: the older
reader reads an explicit value as it read the missing one."""
from __future__ import annotations

import json

from alembic import op
import sqlalchemy as sa


revision = "0010"
down_revision = "0009"

READ_BEFORE = {"estimate_noise": False, "calibration_fraction": 0.0}

policies = sa.table("policies", sa.column("id", sa.Integer()), sa.column("params", sa.JSON()))


def upgrade() -> None:
    bind = op.get_bind()
    for policy_id, params in bind.execute(sa.select(policies.c.id, policies.c.params)).all():
        if isinstance(params, str):  # some drivers hand JSON back as text
            params = json.loads(params)
        missing = {k: v for k, v in READ_BEFORE.items() if params.get(k) is None}
        if missing:
            new = {**params, **missing}
            bind.execute(policies.update().where(policies.c.id == policy_id).values(params=new))


def downgrade() -> None:
    pass
