"""Settling reward windows: an event whose window has closed gets the sum of its kept parts
(``multiple_rewards="sum"``) or the policy's ``default_reward`` (when it got no reward), and is
marked settled; the learner applies the new rows in log order (README, "Reward windows")."""

from __future__ import annotations

from collections import defaultdict
from datetime import datetime, timedelta

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits import repository
from caldec.service.bandits.metrics import REWARDS, count_learned
from caldec.service.bandits.rewards import reward_locks
from caldec.service.bandits.runtime import PolicyRuntime
from caldec.service.bandits.tables import RewardRow
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import session_scope, utcnow

SETTLE_BATCH = 2000


def settle_due(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    coordination: Coordination,
    *,
    apply: bool,
    now: datetime | None = None,
) -> int:
    """Settle the events whose reward window has closed; how many were settled.

    Each gets the sum of its ``part`` rewards (sum mode) or the policy's default reward (when
    it has one and the event got no reward), then is marked settled. With ``apply`` (the
    learner) the new rows are applied to the model in log order.
    """
    rules = runtime.rules
    if rules.window is None:
        return 0
    settled = 0
    while True:
        with session_scope(factory) as session, reward_locks([runtime], coordination, session):
            moment = now or utcnow()
            due = repository.due_to_settle(
                session, runtime.policy_id, moment - timedelta(seconds=rules.window), SETTLE_BATCH
            )
            if not due:
                return settled
            ids = [d.id for d in due]
            learned = repository.rewards_by_decision(session, ids)
            sums = repository.part_sums(session, ids) if rules.combine == "sum" else {}
            sources: dict[str, int] = defaultdict(int)
            values: list[tuple[str, float]] = []
            for decision in due:
                if decision.id in learned:
                    continue
                if decision.id in sums:
                    value, source = sums[decision.id], "sum"
                elif rules.default is not None:
                    value, source = rules.default, "default"
                else:
                    continue
                session.add(
                    RewardRow(
                        decision_id=decision.id,
                        policy_id=runtime.policy_id,
                        reward=value,
                        source=source,
                        created_at=moment,
                    )
                )
                sources[source] += 1
                values.append((decision.arm, value))
            session.flush()
            repository.mark_settled(session, ids)
            session.commit()
            if apply:
                runtime.apply_logged(session)
        for source, n in sources.items():
            REWARDS.labels(runtime.name, source).inc(n)
        for arm, value in values:
            count_learned(runtime.name, arm, value)
        settled += len(due)
        if len(due) < SETTLE_BATCH:
            return settled
