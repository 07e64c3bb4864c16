"""A logged decision read back (``GET /events/{event_id}``, ``service/events.py``) with its
rewards, and the stored answer of a retried ``/choose-arm``.

A retry of ``/choose-arm`` with the same ``event_id`` and the same request (policy, context as
scored, eligible arms) answers the decision stored the first time, without deciding again or
logging anything: a client that lost the first answer (a timeout, a dropped connection) can
retry safely. The same ``event_id`` with another request is still a 409.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardMessageRow, RewardRow
from caldec.service.db import session_scope
from caldec.service.errors import Conflict
from caldec.service.schemas import iso_utc


def stored_answer(factory: sessionmaker[Session], row: dict[str, Any]) -> dict[str, Any]:
    """The ``/choose-arm`` answer logged for ``row['event_id']`` when ``row`` (the decision a
    retry would log) asks the same thing; else the 409 the clash was."""
    event_id = row["event_id"]
    with session_scope(factory) as session:
        query = select(DecisionRow).where(DecisionRow.event_id == event_id)
        stored = session.scalars(query).first()
        if stored is None:  # the clash was with another process's row that is now gone
            raise Conflict(f"event_id {event_id!r} was already used")
        same = (
            stored.policy_id == row["policy_id"]
            and stored.context == row["context"]
            and (stored.eligible or None) == (row["eligible"] or None)
        )
        if not same:
            raise Conflict(
                f"event_id {event_id!r} was already used for another request (its policy, "
                "context or eligible arms differ); a retry must repeat the request exactly"
            )
        if stored.probability is None:
            raise Conflict(
                f"event_id {event_id!r} was logged before decisions carried their probability "
                "(migration 0008) and cannot be answered again"
            )
        return _answer(stored)


def _answer(stored: DecisionRow) -> dict[str, Any]:
    none: list[float | None] = [None] * len(stored.scores)
    probabilities: list[float | None] = list(stored.probabilities or none)
    return {
        "event_id": stored.event_id,
        "arm": stored.arm,
        "probability": stored.probability,
        "model_version": stored.model_version,
        "scores": [
            {**score, "probability": p}
            for score, p in zip(stored.scores, probabilities, strict=True)
        ],
    }


def decision_view(factory: sessionmaker[Session], event_id: str) -> dict[str, Any] | None:
    """A logged decision with its reward and reward messages (``None`` when unknown)."""
    with session_scope(factory) as session:
        decision = session.scalars(
            select(DecisionRow).where(DecisionRow.event_id == event_id)
        ).first()
        return None if decision is None else _decision_view(session, decision)


def _decision_view(session: Session, decision: DecisionRow) -> dict[str, Any]:
    policy = session.get(PolicyRow, decision.policy_id)
    reward = session.scalars(select(RewardRow).where(RewardRow.decision_id == decision.id)).first()
    messages = session.scalars(
        select(RewardMessageRow)
        .where(RewardMessageRow.decision_id == decision.id)
        .order_by(RewardMessageRow.id)
    ).all()
    return {
        "kind": "decision",
        "event_id": decision.event_id,
        "policy": None if policy is None else policy.name,
        "created_at": iso_utc(decision.created_at),
        "context": decision.context,
        "eligible": decision.eligible,
        **_answer(decision),
        # the reward the model learned (a window's sum once it closed), and every message
        "reward": None
        if reward is None
        else {
            "reward": reward.reward,
            "source": reward.source,
            "created_at": iso_utc(reward.created_at),
            "quarantined": reward.quarantined,
        },
        "reward_messages": [
            {
                "reward_id": m.reward_key,
                "reward": m.reward,
                "kind": m.kind,
                "created_at": iso_utc(m.created_at),
            }
            for m in messages
        ],
        "settled": decision.settled,
    }
