"""``GET /policies/{name}/pending``: the reward windows still open (README, "Reward windows").

A policy with ``reward_window_seconds`` learns an event's reward when its window closes; until
then the decision is pending. This counts them, says when the oldest closes, and how many are
overdue (closed, not yet settled by the worker: a stalled worker shows here first).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from fastapi import APIRouter
from sqlalchemy import func, select

from caldec.service.bandits.router import PolicyName, _known_name
from caldec.service.bandits.tables import DecisionRow, PolicyRow
from caldec.service.db import session_scope
from caldec.service.deps import ReadKey, SessionFactoryDep, check_policy
from caldec.service.errors import NotFound
from caldec.service.schemas import as_utc, iso_utc

router = APIRouter()


@router.get("/policies/{name}/pending", tags=["policies"])
def get_pending(name: PolicyName, factory: SessionFactoryDep, key: ReadKey) -> dict[str, Any]:
    """The open reward windows: ``{"window_seconds", "open", "overdue", "oldest_decision_at",
    "next_close_at"}`` (``window_seconds`` null and nothing open for a policy without one)."""
    check_policy(key, _known_name(name))
    now = datetime.now(UTC)
    with session_scope(factory) as session:
        policy = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        window = (policy.params or {}).get("reward_window_seconds")
        unsettled = (DecisionRow.policy_id == policy.id) & DecisionRow.settled.is_(False)
        count, oldest = session.execute(
            select(func.count(), func.min(DecisionRow.created_at)).where(unsettled)
        ).one()
        overdue = 0
        if window is not None:
            cutoff = now - timedelta(seconds=float(window))
            overdue = session.scalar(
                select(func.count()).where(unsettled, DecisionRow.created_at < cutoff)
            ) or 0  # fmt: skip
    oldest_at = as_utc(oldest) if oldest is not None else None
    closes = oldest_at + timedelta(seconds=float(window)) if oldest_at and window else None
    return {
        "policy": name,
        "window_seconds": window,
        "open": int(count) - int(overdue),
        "overdue": int(overdue),
        "oldest_decision_at": iso_utc(oldest_at) if oldest_at else None,
        "next_close_at": iso_utc(closes) if closes else None,
    }
