"""``GET /policies/{name}/stats?from=&to=&bucket=``: how a policy is doing over time, from its
log: per time bucket the decisions, the rewarded ones, the reward sum and mean, and each arm's
share of them (what the dashboard draws).

The rows of the range are streamed (``yield_per``) and counted here, the same on SQLite and
PostgreSQL; a range holds at most ``MAX_BUCKETS`` buckets, so the answer stays small however
long the log. A decision counts in the bucket of its ``created_at``, and its reward with it
(whenever the reward arrived).
"""

from __future__ import annotations

import math
from collections import defaultdict
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits.log_router import _utc
from caldec.service.bandits.router import PolicyName, _known_name
from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardRow
from caldec.service.core.db import session_scope
from caldec.service.core.deps import ReadKey, SessionFactoryDep, check_policy
from caldec.service.core.errors import InvalidInput, NotFound
from caldec.service.core.schemas import as_utc

router = APIRouter()
BUCKETS = {"minute": 60, "hour": 3600, "day": 86400}
MAX_BUCKETS = 2000
EARLIEST = datetime(1970, 1, 1, tzinfo=UTC)  # the bounds the 422 states, both included
LATEST = datetime(2200, 1, 1, tzinfo=UTC) - timedelta(microseconds=1)


def policy_stats(
    factory: sessionmaker[Session], name: str, start: datetime, end: datetime, bucket: int
) -> dict[str, Any]:
    if not start < end:
        raise InvalidInput("'from' must be before 'to'")
    n_buckets = math.ceil((end - start).total_seconds() / bucket)
    if n_buckets > MAX_BUCKETS:
        raise InvalidInput(
            f"{n_buckets} buckets asked for; at most {MAX_BUCKETS} (a larger bucket or a "
            "shorter range)"
        )
    with session_scope(factory) as session:
        policy = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        rows = session.execute(
            select(DecisionRow.created_at, DecisionRow.arm, RewardRow.reward)
            .outerjoin(  # a quarantined reward was never learned: not counted
                RewardRow,
                (RewardRow.decision_id == DecisionRow.id) & RewardRow.quarantined.is_(None),
            )
            .where(
                DecisionRow.policy_id == policy.id,
                DecisionRow.created_at >= start,
                DecisionRow.created_at < end,
            )
            .execution_options(yield_per=10_000)
        )
        counts: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(_zero))
        for created, arm, reward in rows:
            index = int((as_utc(created) - start).total_seconds() // bucket)
            cell = counts[index][arm]
            cell[0] += 1
            if reward is not None:
                cell[1] += 1
                cell[2] += reward
        arms = list(policy.arms)
    return {
        "policy": name,
        "from": start.isoformat(),
        "to": end.isoformat(),
        "bucket_seconds": bucket,
        "arms": arms,
        "buckets": [_bucket(start, bucket, i, counts.get(i, {})) for i in range(n_buckets)],
    }


def _zero() -> list[float]:
    return [0, 0, 0.0]  # decisions, rewarded, reward sum


def _bucket(
    start: datetime, size: int, index: int, cells: dict[str, list[float]]
) -> dict[str, Any]:
    decisions = int(sum(c[0] for c in cells.values()))
    rewarded = int(sum(c[1] for c in cells.values()))
    total = float(sum(c[2] for c in cells.values()))
    return {
        "start": (start + timedelta(seconds=size * index)).isoformat(),
        "decisions": decisions,
        "rewarded": rewarded,
        "reward_sum": total,
        "reward_mean": total / rewarded if rewarded else None,
        "by_arm": {
            arm: {"decisions": int(c[0]), "rewarded": int(c[1]), "reward_sum": float(c[2])}
            for arm, c in sorted(cells.items())
        },
    }


@router.get("/policies/{name}/stats", tags=["policies"])
def get_stats(
    name: PolicyName,
    factory: SessionFactoryDep,
    key: ReadKey,
    start: Annotated[datetime | None, Query(alias="from")] = None,
    end: Annotated[datetime | None, Query(alias="to")] = None,
    bucket: Annotated[Literal["minute", "hour", "day"], Query()] = "hour",
) -> dict[str, Any]:
    """Decisions, rewarded decisions, reward sum and mean per time bucket, and per arm, for the
    decisions with ``created_at < to`` in the buckets from the one holding ``from`` (default:
    the last 24 hours, or the 24 hours before ``to``; buckets are aligned in UTC, so the first
    may start before ``from``)."""
    check_policy(key, _known_name(name))
    end = _utc(end) or datetime.now(UTC)
    start = _utc(start)
    for moment in (start, end):
        if moment is not None and not EARLIEST <= moment <= LATEST:
            raise InvalidInput("'from' and 'to' must lie between 1970 and 2199")
    start = start or end - timedelta(days=1)
    size = BUCKETS[bucket]
    # buckets aligned on the bucket size (whole hours, days in UTC): stable as time moves on
    aligned = datetime.fromtimestamp(start.timestamp() // size * size, tz=UTC)
    return policy_stats(factory, name, aligned, end, size)
