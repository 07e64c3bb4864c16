"""A logged decision read back (``GET /events/{event_id}``, ``service/events.py``) with its
rewards, and the stored answer of a retried ``/choose-arm``.

A retry of ``/choose-arm`` with the same ``event_id`` and the same request (policy, context,
``arms`` or ``excluded_arms`` as sent: its fingerprint, ``request_sha``) answers the decision
stored the first time, without deciding again or logging anything, whatever changed since (arms
added or retired, a new model version, an archived policy): a client that lost the first answer
(a timeout, a dropped connection) can retry safely. The same ``event_id`` with another request
is still a 409. Event ids are unique per policy: another policy's ids are never consulted.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardMessageRow, RewardRow
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict
from caldec.service.core.schemas import iso_utc


def stored_answer(factory: sessionmaker[Session], row: dict[str, Any]) -> dict[str, Any]:
    """The ``/choose-arm`` answer logged for ``row['event_id']`` when ``row`` (the decision a
    retry would log) asks the same thing; else the 409 the clash was."""
    event_id = row["event_id"]
    with session_scope(factory) as session:
        stored = _stored(session, row["policy_id"], event_id)
        if stored is None:  # the clash was with another process's row that is now gone
            raise Conflict(f"event_id {event_id!r} was already used")
        if stored.request_sha is None and _imported(session, stored):
            raise Conflict(
                f"event_id {event_id!r} was imported (logged by another system, not answered "
                "by this one); give this decision another event id"
            )
        if stored.request_sha is not None and row.get("request_sha") is not None:
            same = stored.request_sha == row["request_sha"]
        else:  # logged before migration 0009: the request as it was scored
            same = stored.context == row["context"] and (stored.eligible or None) == (
                row["eligible"] or None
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


def replay_of(
    factory: sessionmaker[Session], policy_id: int, event_id: str, request_sha: str
) -> dict[str, Any] | None:
    """The stored answer of a request with this fingerprint under ``event_id`` (a retry that
    can no longer be decided: the policy archived, its arms retired), else ``None``."""
    with session_scope(factory) as session:
        stored = _stored(session, policy_id, event_id)
        if stored is None or stored.request_sha != request_sha or stored.probability is None:
            return None
        return _answer(stored)


def _stored(session: Session, policy_id: int, event_id: str) -> DecisionRow | None:
    return session.scalars(
        select(DecisionRow).where(
            DecisionRow.policy_id == policy_id, DecisionRow.event_id == event_id
        )
    ).first()


def _imported(session: Session, stored: DecisionRow) -> bool:
    """Whether ``stored`` came from ``caldec import`` (its reward's source says so)."""
    source = session.scalar(select(RewardRow.source).where(RewardRow.decision_id == stored.id))
    return source == "import"


def _answer(stored: DecisionRow, arms: list[str] | None = None) -> dict[str, Any]:
    """The decision as ``/choose-arm`` answered it (``arms``: the policy's, to read an imported
    round's probabilities, which cover every arm that was eligible, not just the scored one)."""
    probabilities: list[float | None] = [None] * len(stored.scores)
    named = stored.eligible if stored.eligible is not None else arms
    if stored.probabilities is not None and len(stored.probabilities) == len(stored.scores):
        probabilities = list(stored.probabilities)
    elif stored.probabilities is not None and named is not None:
        # an imported round: the logged arm's score, every eligible arm's probability
        by_arm = dict(zip(named, stored.probabilities, strict=False))
        probabilities = [by_arm.get(str(score.get("arm"))) for score in stored.scores]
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


def decision_views(
    factory: sessionmaker[Session],
    event_id: str,
    allowed: frozenset[str] | None,
    policy: str | None = None,
    *,
    messages_after: int = 0,
    messages_limit: int = 100,
) -> list[dict[str, Any]]:
    """The decisions logged under ``event_id`` in the policies a key may read (``allowed``;
    ``None``: every policy), or in ``policy`` alone, with their rewards and a page of their
    reward messages (after the first ``messages_after`` of each)."""
    with session_scope(factory) as session:
        query = (
            select(DecisionRow, PolicyRow.name, PolicyRow.arms)
            .join(PolicyRow, PolicyRow.id == DecisionRow.policy_id)
            .where(DecisionRow.event_id == event_id)
            .order_by(DecisionRow.id)
        )
        if policy is not None:
            query = query.where(PolicyRow.name == policy)
        rows = session.execute(query).all()
        return [
            _decision_view(session, decision, name, arms, messages_after, messages_limit)
            for decision, name, arms in rows
            if allowed is None or name in allowed
        ]


def _decision_view(
    session: Session,
    decision: DecisionRow,
    policy: str,
    arms: list[str],
    after: int,
    limit: int,
) -> dict[str, Any]:
    reward = session.scalars(select(RewardRow).where(RewardRow.decision_id == decision.id)).first()
    messages = session.scalars(
        select(RewardMessageRow)
        .where(RewardMessageRow.decision_id == decision.id)
        .order_by(RewardMessageRow.id)
        .offset(after)  # a position within this event (an id would count other tenants')
        .limit(limit + 1)
    ).all()
    more = len(messages) > limit
    messages = messages[:limit]
    return {
        "kind": "decision",
        "event_id": decision.event_id,
        "policy": policy,
        "created_at": iso_utc(decision.created_at),
        "context": decision.context,
        "eligible": decision.eligible,
        **_answer(decision, list(arms)),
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
        # the next page of reward messages: GET again with ?messages_after=<this>
        "reward_messages_next": after + limit if more else None,
        "settled": decision.settled,
    }
