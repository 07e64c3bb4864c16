"""``GET /policies/{name}/pending``: the reward windows still open (README, "Reward windows").

A policy with ``reward_window_seconds`` learns an event's reward when its window closes; until
then the decision is pending. This counts them, says when the oldest closes, and how many are
overdue (closed, not yet settled by the worker: a stalled worker shows here first).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from fastapi import APIRouter
from sqlalchemy import func, select, text

from caldec.service.bandits.router import PolicyName, _known_name
from caldec.service.bandits.tables import UNSETTLED, DecisionRow, PolicyRow
from caldec.service.core.db import session_scope
from caldec.service.core.deps import ReadKey, SessionFactoryDep, check_policy
from caldec.service.core.errors import NotFound
from caldec.service.core.schemas import as_utc, iso_utc

router = APIRouter()


@router.get("/policies/{name}/pending", tags=["policies"])
def get_pending(name: PolicyName, factory: SessionFactoryDep, key: ReadKey) -> dict[str, Any]:
    """The open reward windows: ``{"window_seconds", "open", "overdue",
    "oldest_open_decision_at", "next_close_at"}``; ``overdue`` counts the windows that closed
    (at or before now, as the worker settles them) and were not settled yet. A policy without a
    window has ``window_seconds`` null and nothing open."""
    check_policy(key, _known_name(name))
    now = datetime.now(UTC)
    with session_scope(factory) as session:
        policy = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        window = policy.config.reward_window_seconds
        dialect = session.get_bind().dialect.name
        # the form of the partial index ix_decisions_unsettled, so the query uses it
        unsettled = text(UNSETTLED.get(dialect, UNSETTLED["postgresql"]))
        mine = DecisionRow.policy_id == policy.id
        cutoff = now - timedelta(seconds=float(window or 0.0))
        count, oldest_open = session.execute(
            select(func.count(), func.min(DecisionRow.created_at)).where(
                mine, unsettled, DecisionRow.created_at > cutoff
            )
        ).one()
        overdue = session.scalar(
            select(func.count()).where(mine, unsettled, DecisionRow.created_at <= cutoff)
        ) or 0  # fmt: skip
    oldest_at = as_utc(oldest_open) if oldest_open is not None and window else None
    closes = oldest_at + timedelta(seconds=float(window)) if oldest_at and window else None
    return {
        "policy": name,
        "window_seconds": window,
        "open": int(count) if window else 0,
        "overdue": int(overdue) if window else 0,
        "oldest_open_decision_at": iso_utc(oldest_at) if oldest_at else None,
        "next_close_at": iso_utc(closes) if closes else None,
    }
