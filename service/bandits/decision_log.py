"""The decision log: every decision is durable before its answer is sent.

Decisions are batched by a group committer (``service/core/group_commit.py``): ``inline`` on the
event loop, ``thread`` in a writer thread, or ``off`` (one transaction per decision in the
thread pool, ``write_now``). A reused event id is a 409 for that request only.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits.tables import DecisionRow
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import insert_event_row
from caldec.service.core.errors import Conflict
from caldec.service.core.group_commit import GroupCommitter
from caldec.service.core.settings import Settings


def decision_log_mode(setting: str, dialect: str) -> str:
    """``auto``: on SQLite ``inline`` (group commit on the event loop, which never waits for a
    lock: a locked database puts the batch back, see ``service/core/group_commit.py``); on
    PostgreSQL ``thread`` (a commit waits on the network, and a stalled server must not stall
    the loop). docs/load and issue 12's stall measurements chose these."""
    if setting != "auto":
        return setting
    return "inline" if dialect == "sqlite" else "thread"


def decision_conflict(row: dict[str, Any]) -> Exception:
    return Conflict(f"event_id {row['event_id']!r} was already used")


def start(engine: Engine, settings: Settings, coordination: Coordination) -> GroupCommitter | None:
    """The running group committer of ``CALDEC_DECISION_LOG`` (``None`` when it is ``off``)."""
    mode = decision_log_mode(settings.decision_log, engine.dialect.name)
    if mode == "off":
        return None
    committer = GroupCommitter(
        engine,
        DecisionRow.__table__,
        mode=mode,
        on_conflict=decision_conflict,
        wait_seconds=settings.decision_log_wait_ms / 1000.0,
        serialize=coordination.sqlite_writes,
        name="caldec-decision-log",
        timeout=settings.db_timeout_seconds,
    )
    committer.start()
    return committer


def write_now(factory: sessionmaker[Session], decision: dict[str, Any]) -> None:
    """Log one decision in its own transaction (no group commit)."""
    insert_event_row(factory, DecisionRow.__table__, decision, decision["event_id"])
