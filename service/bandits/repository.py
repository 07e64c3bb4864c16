"""Database access of the bandit domain: the queries several modules share. A query only one
flow needs sits beside that flow (export, settling, versions, lifecycle, stats, ...)."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import func, select, text, update
from sqlalchemy.orm import Session

from caldec.service.bandits.tables import (
    UNSETTLED,
    DecisionRow,
    PolicyRow,
    RewardMessageRow,
    RewardRow,
)


def policy_by_name(session: Session, name: str) -> PolicyRow | None:
    return session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()


def all_policies(session: Session) -> Sequence[PolicyRow]:
    return session.scalars(select(PolicyRow).order_by(PolicyRow.id)).all()


def policy_page(
    session: Session, after: int, limit: int, allowed: frozenset[str] | None = None
) -> Sequence[PolicyRow]:
    """Up to ``limit`` policies with ids above ``after``, by id (cursor paging), among
    ``allowed`` (``None``: every policy; filtered here, so that neither the page nor its
    cursor tells a restricted key of policies it may not see)."""
    query = select(PolicyRow).where(PolicyRow.id > after)
    if allowed is not None:
        query = query.where(PolicyRow.name.in_(sorted(allowed)))
    return session.scalars(query.order_by(PolicyRow.id).limit(limit)).all()


def all_sizes(session: Session) -> Sequence[Any]:
    """Every policy's arms, feature count and parameters (for the memory quota)."""
    return session.execute(select(PolicyRow.arms, PolicyRow.n_features, PolicyRow.params)).all()


def policy_count(session: Session) -> int:
    return int(session.scalar(select(func.count()).select_from(PolicyRow)) or 0)


def rewards_after(session: Session, policy_id: int, position: int) -> Sequence[Any]:
    """Rewards of a policy logged after ``position``, in log order, with their decisions."""
    return session.execute(
        select(
            RewardRow.id,
            RewardRow.reward,
            DecisionRow.arm_index,
            DecisionRow.context,
            DecisionRow.is_calibration,
            RewardRow.source,
        )
        .join(DecisionRow, DecisionRow.id == RewardRow.decision_id)
        .where(
            RewardRow.policy_id == policy_id,
            RewardRow.id > position,
            RewardRow.quarantined.is_(None),
        )
        .order_by(RewardRow.id)
    ).all()


def quarantine_reward(session: Session, reward_id: int, reason: str) -> None:
    """Flag a logged reward the model cannot learn, so no replay tries it again."""
    session.execute(
        update(RewardRow).where(RewardRow.id == reward_id).values(quarantined=reason[:300])
    )


def calibration_rows(
    session: Session, policy_id: int, up_to: int, *, window: int, after: int = 0
) -> Sequence[Any]:
    """The newest ``window`` calibration rewards at log positions in ``(after, up_to]``: every
    observed reward the regression learned (not defaults, nor events withheld before migration
    0005; ``after`` is the position of the newest rollback or reset, before which the served
    model did not learn the log)."""
    query = (
        select(
            RewardRow.id,
            RewardRow.reward,
            DecisionRow.event_id,
            DecisionRow.arm_index,
            DecisionRow.context,
            DecisionRow.scores,
        )
        .join(DecisionRow, DecisionRow.id == RewardRow.decision_id)
        .where(
            RewardRow.policy_id == policy_id,
            RewardRow.id <= up_to,
            RewardRow.id > after,
            RewardRow.source != "default",  # assumed rewards never calibrate
            RewardRow.quarantined.is_(None),
        )
    )
    query = query.where(DecisionRow.is_calibration.is_(False))
    rows = session.execute(query.order_by(RewardRow.id.desc()).limit(window)).all()
    return rows[::-1]


def decisions_by_event(
    session: Session, event_ids: Sequence[str]
) -> dict[str, list[tuple[DecisionRow, str]]]:
    """The decisions logged under each id in every policy (ids are unique per policy), each
    with its policy's name."""
    rows = session.execute(
        select(DecisionRow, PolicyRow.name)
        .join(PolicyRow, PolicyRow.id == DecisionRow.policy_id)
        .where(DecisionRow.event_id.in_(event_ids))
        .order_by(DecisionRow.id)
    ).all()
    found: dict[str, list[tuple[DecisionRow, str]]] = {}
    for decision, name in rows:
        found.setdefault(decision.event_id, []).append((decision, name))
    return found


def rewards_by_decision(session: Session, decision_ids: Sequence[int]) -> dict[int, RewardRow]:
    rows = session.scalars(select(RewardRow).where(RewardRow.decision_id.in_(decision_ids))).all()
    return {row.decision_id: row for row in rows}


def messages_by_decision(
    session: Session, decision_ids: Sequence[int]
) -> dict[tuple[int, str], RewardMessageRow]:
    rows = session.scalars(
        select(RewardMessageRow).where(RewardMessageRow.decision_id.in_(decision_ids))
    ).all()
    return {(row.decision_id, row.reward_key): row for row in rows}


def due_to_settle(
    session: Session, policy_id: int, cutoff: datetime, limit: int
) -> Sequence[DecisionRow]:
    """Unsettled decisions of a policy made at or before ``cutoff`` (their window closed)."""
    unsettled = text(UNSETTLED.get(session.get_bind().dialect.name, "settled = false"))
    return session.scalars(
        select(DecisionRow)
        .where(DecisionRow.policy_id == policy_id, unsettled, DecisionRow.created_at <= cutoff)
        .order_by(DecisionRow.id)
        .limit(limit)
    ).all()


def part_sums(session: Session, decision_ids: Sequence[int]) -> dict[int, float]:
    """The sum of each event's ``part`` rewards (sum mode)."""
    rows = session.execute(
        select(RewardMessageRow.decision_id, func.sum(RewardMessageRow.reward))
        .where(RewardMessageRow.decision_id.in_(decision_ids), RewardMessageRow.kind == "part")
        .group_by(RewardMessageRow.decision_id)
    ).all()
    return {int(d): float(v) for d, v in rows}


def mark_settled(session: Session, decision_ids: Sequence[int]) -> None:
    session.execute(
        update(DecisionRow).where(DecisionRow.id.in_(decision_ids)).values(settled=True)
    )


def counts(session: Session, policy_id: int) -> dict[str, Any]:
    """The policy's logged decisions (and when the newest was made) and its rewards by split."""
    decisions, newest = session.execute(
        select(func.count(), func.max(DecisionRow.created_at))
        .select_from(DecisionRow)
        .where(DecisionRow.policy_id == policy_id)
    ).one()
    quarantined = RewardRow.quarantined.is_not(None)
    by_split = session.execute(
        select(DecisionRow.is_calibration, quarantined, func.count())
        .select_from(RewardRow)
        .join(DecisionRow, DecisionRow.id == RewardRow.decision_id)
        .where(RewardRow.policy_id == policy_id)
        .group_by(DecisionRow.is_calibration, quarantined)
    ).all()
    split: dict[bool, int] = {}
    bad = 0
    for held_out, is_bad, n in by_split:
        if is_bad:
            bad += int(n)
        else:
            split[bool(held_out)] = int(n)
    return {
        "decisions": int(decisions or 0),
        "last_decision_at": newest,
        "held_out": split.get(True, 0),
        "in_sample": split.get(False, 0),
        "quarantined": bad,
    }
