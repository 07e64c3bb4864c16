"""calibrated reward forecast: CalLinUCB's new parameters written into stored policies

CalLinUCB now calibrates the predictive forecast of a reward, not the posterior of the mean, and
adds the parameters reward_type, binary_recalibrator and score: stored CalLinUCB policies get
those parameters' defaults written into their stored parameters (their other parameters stay
as they were, though new policies get other defaults for estimate_noise, calibration and
calibration_window). Their stored recalibrators calibrated the other distribution: the model
loader ignores them, and the policy is LinUCB until its next refit. Events they withheld from
the regression stay withheld (decisions.is_calibration), so replaying their log rebuilds the
same regression. Downgrading drops the recalibrators of CalLinUCB versions (the older code
cannot read the new layout): those policies are LinUCB until their next refit there.
"""

from __future__ import annotations

import json

from alembic import op
import sqlalchemy as sa


revision = "0005"
down_revision = "0004"

NEW_PARAMS = {"reward_type": "continuous", "binary_recalibrator": "platt", "score": "quantile"}

model_versions = sa.table(
    "model_versions",
    sa.column("policy_id", sa.Integer()),
    sa.column("recalibrator", sa.LargeBinary()),
)

policies = sa.table(
    "policies",
    sa.column("id", sa.Integer()),
    sa.column("algorithm", sa.String()),
    sa.column("params", sa.JSON()),
)


def _rewrite(change) -> None:
    bind = op.get_bind()
    rows = bind.execute(
        sa.select(policies.c.id, policies.c.params).where(policies.c.algorithm == "callinucb")
    ).all()
    for policy_id, params in rows:
        if isinstance(params, str):  # some drivers hand JSON back as text
            params = json.loads(params)
        new = change(dict(params))
        if new != params:
            bind.execute(policies.update().where(policies.c.id == policy_id).values(params=new))


def upgrade() -> None:
    _rewrite(lambda params: {**NEW_PARAMS, **params})


def downgrade() -> None:
    _rewrite(lambda params: {k: v for k, v in params.items() if k not in NEW_PARAMS})
    calibrated = sa.select(policies.c.id).where(policies.c.algorithm == 'callinucb')
    op.get_bind().execute(
        model_versions.update()
        .where(model_versions.c.policy_id.in_(calibrated))
        .values(recalibrator=None)
    )
