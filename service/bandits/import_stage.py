"""Pass 1 of ``caldec import`` (``service.bandits.importer``): each chunk of the file held to
the API's rules, scored and learned by a copy of the policy's model, and staged in a temporary
table of the import's own connection; and the ``INSERT ... SELECT`` of pass 2 that copies the
staged rounds into the log.

The checks (``check_chunk``, ``check_ids``) are the API's: event ids by its name rule
(``service.core.schemas.NAME_PATTERN``, 1 to 128 characters), once in the file and unused by the
policy; contexts within the policy's ``feature_bound``; rewards within its reward rules
(``RewardRules.reward_error``). ``models.ope.log_checks`` has already checked the rest of each
chunk (indices, probabilities, eligible sets) as the reader produced it.
"""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    Column,
    Float,
    Integer,
    MetaData,
    String,
    Table,
    and_,
    cast,
    insert,
    literal,
    null,
    select,
)
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.linucb import LinUCB
from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import LogChunk, LogStream
from caldec.models.types import FloatArray
from caldec.service.bandits.runtime import PolicyRuntime
from caldec.service.bandits.tables import DecisionRow, RewardRow
from caldec.service.core.db import utcnow
from caldec.service.core.errors import Conflict, InvalidInput
from caldec.service.core.schemas import NAME_PATTERN

EVENT_ID = re.compile(NAME_PATTERN)
MAX_EVENT_ID = 128


@contextmanager
def connection(engine: Engine) -> Iterator[Connection]:
    """A connection of its own (the temporary table lives in it); on SQLite its temp store
    is a file, whatever the build's default, so the staged rows stay out of memory."""
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            before = conn.exec_driver_sql("PRAGMA temp_store").scalar()
            conn.exec_driver_sql("PRAGMA temp_store = FILE")
            conn.commit()
            try:
                yield conn
            finally:
                if not conn.invalidated:
                    conn.rollback()
                    conn.exec_driver_sql(f"PRAGMA temp_store = {int(before or 0)}")
        else:
            yield conn


class Staging:
    """The temporary table of staged rounds (this connection's only; dropped at the end)."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.table = Table(
            f"caldec_import_{uuid.uuid4().hex[:12]}",
            MetaData(),
            Column("seq", Integer, primary_key=True, autoincrement=False),
            Column("place", Integer),
            Column("event_id", String(MAX_EVENT_ID), unique=True),
            Column("context", JSON),
            Column("arm", String(100)),
            Column("arm_index", Integer),
            Column("scores", JSON),
            Column("probability", Float, nullable=True),
            Column("eligible", JSON, nullable=True),
            Column("probabilities", JSON, nullable=True),
            Column("reward", Float),
            prefixes=["TEMPORARY"],
        )
        self.created = False

    def create(self, session: Session) -> None:
        self.table.create(session.connection())
        self.created = True

    def drop(self) -> None:
        """Best effort: a connection that cannot drop it is closed instead (its temporary
        table goes with it), and the error that ended the import is the one reported."""
        if not self.created:
            return
        try:
            self.conn.rollback()
            self.table.drop(self.conn, checkfirst=True)
            self.conn.commit()
        except DBAPIError:
            self.conn.invalidate()


@dataclass
class Staged:
    rounds: int = 0
    skipped: int = 0
    forecast_version: int = 0


def stage(
    session: Session,
    staging: Staging,
    stream: LogStream,
    runtime: PolicyRuntime,
    policy_id: int | None,
    prefix: str,
    chunk_rounds: int,
    progress: Callable[[int], None] | None,
) -> Staged:
    """Pass 1: check, score and learn every chunk, and stage its rows."""
    staging.create(session)
    session.commit()
    staged = Staged(forecast_version=runtime.version)
    table = staging.table
    for chunk in stream.chunks(chunk_rounds):
        events = [f"{prefix}{e}" for e in chunk.log.event_ids]
        check_chunk(runtime, chunk, events)
        check_ids(session, table, chunk, events, policy_id, runtime.name)
        rows = staged_rows(runtime, chunk, events)
        session.execute(insert(table), rows)
        session.commit()  # the temporary table only: nothing of the database is locked
        staged.rounds += chunk.log.n
        staged.skipped += int(np.count_nonzero(np.isnan(chunk.log.pscores)))
        if progress is not None:
            progress(staged.rounds)
    return staged


def check_chunk(runtime: PolicyRuntime, chunk: LogChunk, events: list[str]) -> None:
    """The rules the API holds every decision and reward of ``runtime`` to, on a checked chunk
    (``models.ope.log_checks`` did the rest): the event-id name rule, ``feature_bound``, the
    reward rules."""
    log = chunk.log
    problems: list[tuple[int, str]] = []  # the first of each rule's; the earliest is told
    for i, event in enumerate(events):
        if not (0 < len(event) <= MAX_EVENT_ID and EVENT_ID.fullmatch(event)):
            problems.append((i, f"event id {event!r} must be 1 to {MAX_EVENT_ID} characters of "
                                "A-Z a-z 0-9 _ . : - (not dots alone)"))  # fmt: skip
            break
    bound = runtime.rules.feature_bound
    over = np.abs(log.contexts.reshape(log.n, -1)).max(axis=1, initial=0.0) > bound
    if over.any():
        problems.append((int(np.flatnonzero(over)[0]), f"context values must lie in "
                         f"[-{bound:g}, {bound:g}] (the policy's feature_bound)"))  # fmt: skip
    for i, reward in enumerate(log.rewards.tolist()):
        why = runtime.rules.reward_error(reward)
        if why is not None:
            problems.append((i, f"the policy {why}"))
            break
    if problems:
        i, why = min(problems)
        raise InvalidInput(f"{chunk.place(i)}: {why}")


def check_ids(
    session: Session,
    table: Table,
    chunk: LogChunk,
    events: list[str],
    policy_id: int | None,
    name: str,
) -> None:
    """Each event id once in the file, and not used by this policy already (another policy's
    ids are its own: event ids are unique per policy)."""
    seen: dict[str, int] = {}
    for i, event in enumerate(events):
        if event in seen:
            raise InvalidInput(
                f"{chunk.place(i)}: event id {event!r} repeats {chunk.unit} "
                f"{int(chunk.numbers[seen[event]])} (give --event-prefix per file)"
            )
        seen[event] = i
    earlier = session.execute(
        select(table.c.event_id, table.c.place).where(table.c.event_id.in_(events)).limit(1)
    ).first()
    if earlier is not None:
        i = seen[earlier.event_id]
        raise InvalidInput(
            f"{chunk.place(i)}: event id {earlier.event_id!r} repeats {chunk.unit} "
            f"{earlier.place} (give --event-prefix per file)"
        )
    if policy_id is None:
        return
    taken = session.scalars(
        select(DecisionRow.event_id)
        .where(DecisionRow.policy_id == policy_id, DecisionRow.event_id.in_(events))
        .limit(1)
    ).first()
    if taken is not None:
        raise Conflict(
            f"{chunk.place(seen[taken])}: event_id {taken!r} was already used by policy "
            f"{name!r} (give another --event-prefix)"
        )


def staged_rows(runtime: PolicyRuntime, chunk: LogChunk, events: list[str]) -> list[dict[str, Any]]:
    """The staged rows of a chunk, scored by the model as it learns them in order (the scores
    are the prequential forecast a refit calibrates on)."""
    log = chunk.log
    model = runtime.model
    arms = runtime.arms
    per_arm = log.contexts.ndim == 3
    actions, rewards = log.actions.tolist(), log.rewards.tolist()
    pscores, places = log.pscores.tolist(), chunk.numbers.tolist()
    nan_rows: Any = [] if log.action_dist is None else np.isnan(log.action_dist).all(axis=1)
    unknown: list[bool] = list(nan_rows)
    rows = []
    for i in range(log.n):
        x = log.contexts[i]
        arm = actions[i]
        row = x[arm] if per_arm else x
        # only the logged arm's forecast is a calibration point: score that one (O(d^2), not
        # O(K d^2)); every arm's logged probability is kept where the log has them
        chosen: dict[str, Any] = {"arm": arms[arm], **forecast_row(model, arm, row)}
        listed = None if log.eligible is None else log.eligible[i]
        eligible = None if listed is None else sorted(int(j) for j in listed)
        probabilities = None  # the scored (eligible) arms', in the policy's order
        if log.action_dist is not None and not unknown[i]:
            dist = log.action_dist[i]
            probabilities = (dist if eligible is None else dist[eligible]).tolist()
        p = pscores[i]
        rows.append(
            {
                "seq": chunk.start + i,
                "place": places[i],
                "event_id": events[i],
                "context": {a: x[j].tolist() for j, a in enumerate(arms)}
                if per_arm
                else x.tolist(),
                "arm": arms[arm],
                "arm_index": arm,
                "scores": [chosen],
                "probability": None if math.isnan(p) else p,
                "eligible": None if eligible is None else [arms[j] for j in eligible],
                "probabilities": probabilities,
                "reward": rewards[i],
            }
        )
        try:
            runtime.learn(arm, row, rewards[i], source="import")
        except ModelInputError as exc:
            raise InvalidInput(f"{chunk.place(i)} ({events[i]}): {exc}") from exc
    return rows


def forecast_row(model: LinUCB, arm: int, x: FloatArray) -> dict[str, float]:
    """``predict_rows`` (``mean``, ``std``) and, for CalLinUCB, ``forecast_rows``
    (``forecast_std``) of one checked row, by their formulas in O(d^2) without their per-call
    checks and copies (a tenth of the cost: the import scores every round before learning it;
    tests/service/bandits/test_import_rules.py holds them to the methods). A hybrid model's
    forecast is its own method's (its leverage needs the shared part)."""
    if isinstance(model, HybridLinUCB):
        mean_row, std_row = model.predict_rows([arm], x[None])
        forecast = {"mean": float(mean_row[0]), "std": float(std_row[0])}
        if isinstance(model, CalLinUCB):
            forecast["forecast_std"] = math.hypot(float(model._sigma[arm]), forecast["std"])
        return forecast
    mean = float(x @ model.theta_[arm])
    leverage = max(float(x @ model.A_inv_[arm] @ x), 0.0)
    if isinstance(model, CalLinUCB):
        sigma = math.sqrt(float(model.noise_var_[arm]))
        std = sigma * math.sqrt(leverage)
        return {"mean": mean, "std": std, "forecast_std": math.hypot(sigma, std)}
    sigma = math.sqrt(model.arm_noise_var(arm)) if model.config.estimate_noise else 1.0
    return {"mean": mean, "std": sigma * math.sqrt(leverage)}


def copy_staged(
    session: Session, table: Table, runtime: PolicyRuntime, forecast_version: int
) -> None:
    """Two ``INSERT ... SELECT``: the staged decisions, then their rewards in file order (a
    reward's id is its log position)."""
    t = table.c
    settled = null() if runtime.rules.window is None else literal(True)
    now = literal(utcnow(), DecisionRow.__table__.c.created_at.type)
    decisions: Table = DecisionRow.__table__  # type: ignore[assignment]
    session.execute(
        insert(decisions).from_select(
            ["event_id", "policy_id", "context", "arm", "arm_index", "scores", "model_version",
             "is_calibration", "created_at", "settled", "probability", "eligible",
             "probabilities"],
            select(
                t.event_id, literal(runtime.policy_id), t.context, t.arm, t.arm_index, t.scores,
                literal(forecast_version), literal(False), now, cast(settled, Boolean),
                t.probability, t.eligible, t.probabilities,
            ).order_by(t.seq),
        )
    )  # fmt: skip
    joined = table.join(
        decisions,
        and_(decisions.c.policy_id == runtime.policy_id, decisions.c.event_id == t.event_id),
    )
    session.execute(
        insert(RewardRow).from_select(
            ["decision_id", "policy_id", "reward", "source", "created_at"],
            select(decisions.c.id, literal(runtime.policy_id), t.reward, literal("import"), now)
            .select_from(joined)
            .order_by(t.seq),
        )
    )
