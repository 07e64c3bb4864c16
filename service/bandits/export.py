"""A policy's log in the layouts other tools read: Vowpal Wabbit's dsjson and OBP's arrays.

Only rounds with a learned reward are exported (a decision still waiting, or a quarantined
reward, is not a round of bandit feedback yet); rounds are read from the database in pages of
``PAGE`` by decision id, so memory stays flat however long the log is.

* ``dsjson``: one line per round in the Decision Service JSON that
  ``vw --cb_explore_adf --dsjson`` reads. Actions are 1-based indices into the policy's arms,
  the chosen one first in ``a`` (with ``_labelIndex`` 0) and the other eligible ones after it;
  ``p`` holds each listed action's probability; the reward becomes the cost
  ``_label_cost = -reward``. Features: the shared context in namespace ``x`` (``f0``, ``f1``,
  ...), each action's name in namespace ``arm`` and, with per-arm contexts, its context in
  ``x``. A round logged before propensities were recorded (migration 0008) cannot be written
  (VW needs ``_label_probability``) and is skipped.
* ``obp``: Open Bandit Pipeline's bandit feedback, one JSON object per round (``action``,
  ``reward``, ``pscore``, ``position`` 0, ``context``, plus ``action_dist`` and ``eligible``);
  ``caldec export`` assembles them into ``.npz`` or ``.parquet`` arrays. Per-arm contexts are
  flattened arm by arm into one ``K * d`` vector (OBP has one context per round). A legacy
  round has ``pscore`` null.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
import orjson
from sqlalchemy import Text, cast, func, select
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.bandits.features import FeatureSchema
from caldec.models.ope.logs import BanditLog
from caldec.service.bandits import repository
from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardRow
from caldec.service.core.errors import InvalidInput, NotFound

FORMATS = ("dsjson", "obp")
PAGE = 2000
PAGE_VALUES = 4_000_000  # about the numbers one page of rows may hold


@dataclass(frozen=True)
class LoggedRound:
    decision_id: int
    event_id: str
    context: Any
    arm_index: int
    probabilities: list[float] | None  # of the scored arms (eligible, or all at the time)
    probability: float | None
    eligible: list[str] | None
    created_at: str  # ISO 8601 with the zone
    reward: float


def eligible_names(round_: LoggedRound, arms: list[str]) -> list[str] | None:
    """The arms this round could choose from (``None``: every arm). A decision made before an
    arm was added scored fewer arms than the policy has now; arms are only ever appended, so
    those were the first ones."""
    if round_.eligible is not None:
        return list(round_.eligible)
    probs = round_.probabilities
    if probs is not None and len(probs) < len(arms):
        return arms[: len(probs)]
    return None


def arm_distribution(round_: LoggedRound, arms: list[str]) -> list[float] | None:
    """The logged probability of every arm of the policy now (0 for arms it could not
    choose), or ``None`` for a decision from before probabilities were logged."""
    probs = round_.probabilities
    if probs is None:
        return None
    if len(probs) == len(arms) and round_.eligible is None:
        return [float(p) for p in probs]
    scored = eligible_names(round_, arms) or arms
    by_arm = dict(zip(scored, probs, strict=False))
    return [float(by_arm.get(a, 0.0)) for a in arms]


@dataclass(frozen=True)
class PolicyShape:
    name: str
    policy_id: int
    arms: list[str]
    n_features: int
    columns: list[str] | None = None  # the declared features' column names, if any

    @cached_property
    def arm_tuple(self) -> tuple[str, ...]:
        return tuple(self.arms)

    @property
    def page_rows(self) -> int:
        """Rows per page: ``PAGE``, fewer for wide policies (a row holds a score per arm and,
        with per-arm contexts, a context per arm), so a page stays near a few million values."""
        per_row = len(self.arms) * (6 + self.n_features) + self.n_features
        return max(50, min(PAGE, PAGE_VALUES // per_row))


def policy_shape(factory: sessionmaker[Session], name: str) -> PolicyShape:
    with factory() as session:
        row: PolicyRow | None = repository.policy_by_name(session, name)
        if row is None:
            raise NotFound(f"unknown policy {name!r}")
        specs = row.config.features
        columns = FeatureSchema.of(specs).columns() if specs else None
        return PolicyShape(row.name, row.id, list(row.arms), row.n_features, columns)


def rounds(
    factory: sessionmaker[Session],
    policy_id: int,
    start: datetime | None = None,
    end: datetime | None = None,
    page: int = PAGE,
) -> Iterator[LoggedRound]:
    """The policy's rewarded rounds in log order (decision id), ``start <= created_at < end``,
    one page per short transaction."""
    for rows in _pages(factory, policy_id, start, end, page):
        for did, event, context, arm, probs, prob, eligible, created, reward in rows:
            yield LoggedRound(
                did, event, _json(context), arm, _json(probs), prob, _json(eligible),
                _iso(created), reward,
            )  # fmt: skip


def _pages(
    factory: sessionmaker[Session],
    policy_id: int,
    start: datetime | None,
    end: datetime | None,
    page: int,
) -> Iterator[list[Any]]:
    after = 0
    while True:
        query = (
            select(
                DecisionRow.id,
                DecisionRow.event_id,
                cast(DecisionRow.context, Text),  # JSON as text, parsed by orjson (5x faster)
                DecisionRow.arm_index,
                cast(DecisionRow.probabilities, Text),
                DecisionRow.probability,
                cast(DecisionRow.eligible, Text),
                cast(DecisionRow.created_at, Text),  # formatted as ISO 8601 as text
                RewardRow.reward,
            )
            .join(RewardRow, RewardRow.decision_id == DecisionRow.id)
            .where(
                DecisionRow.policy_id == policy_id,
                DecisionRow.id > after,
                RewardRow.quarantined.is_(None),
            )
        )
        if start is not None:
            query = query.where(DecisionRow.created_at >= start)
        if end is not None:
            query = query.where(DecisionRow.created_at < end)
        with factory() as session:  # Core, not the ORM's row loading: a third of the cost
            rows = session.connection().execute(query.order_by(DecisionRow.id).limit(page)).all()
        if not rows:
            return
        yield list(rows)
        after = rows[-1][0]


def _json(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return orjson.loads(text)
    except orjson.JSONDecodeError:  # NaN or Infinity, which only the standard parser reads
        return json.loads(text)


def _iso(stored: Any) -> str:
    """A stored time as ISO 8601 with its zone: SQLite keeps ``2026-12-17 06:16:32.123456``
    (written in UTC), PostgreSQL's text is ``2026-12-17 06:16:32.123456+00``."""
    if isinstance(stored, datetime):
        return (stored if stored.tzinfo else stored.replace(tzinfo=UTC)).isoformat()
    text = str(stored).replace(" ", "T", 1)
    date_part, _, clock = text.partition("T")
    for sign in ("+", "-"):
        if sign in clock:
            head, _, zone = clock.rpartition(sign)
            if ":" not in zone:
                zone = f"{zone[:2]}:{zone[2:] or '00'}"
            return f"{date_part}T{head}{sign}{zone}"
    return f"{text}+00:00"


def _features(values: list[float], columns: list[str] | None) -> dict[str, float]:
    """``f0, f1, ...``, or the declared features' columns (``color=red``, ``user#17``); every
    column is written, zeros too, so that a reader gets the whole vector back."""
    names = columns if columns is not None else _plain_names(len(values))
    return dict(zip(names, values, strict=True))


@lru_cache(maxsize=64)
def _plain_names(d: int) -> tuple[str, ...]:
    return tuple(f"f{i}" for i in range(d))


@lru_cache(maxsize=256)
def _action_order(
    arms: tuple[str, ...], chosen: int, eligible: tuple[str, ...] | None
) -> tuple[list[str], list[int], list[dict[str, Any]]]:
    """The listed actions (chosen first), their 1-based ids and their name features: the same
    for every round with this chosen arm and eligible set, so made once."""
    names = eligible if eligible is not None else arms
    order = [arms[chosen], *(a for a in names if a != arms[chosen])]
    index = {a: i for i, a in enumerate(arms)}
    return order, [index[a] + 1 for a in order], [{"arm": {a: 1}} for a in order]


def dsjson_line(round_: LoggedRound, shape: PolicyShape) -> bytes | None:
    """One round as a dsjson line, or ``None`` when it has no logged propensity."""
    if round_.probability is None:
        return None
    named = eligible_names(round_, shape.arms)
    eligible = tuple(named) if named is not None else None
    order, ids, names = _action_order(shape.arm_tuple, round_.arm_index, eligible)
    if isinstance(round_.context, dict):  # per-arm contexts: each action's own features
        zeros = [0.0] * shape.n_features
        context: dict[str, Any] = {
            "_multi": [
                {**named, "x": _features(round_.context.get(arm, zeros), shape.columns)}
                for arm, named in zip(order, names, strict=True)
            ]
        }
    else:
        context = {"x": _features(round_.context, shape.columns), "_multi": names}
    reward = float(round_.reward)
    line: dict[str, Any] = {
        "_label_cost": -reward,
        "_label_probability": float(round_.probability),
        "_label_Action": ids[0],
        "_labelIndex": 0,
        "o": [{"v": reward, "EventId": round_.event_id, "ActionTaken": False}],
        "Timestamp": round_.created_at,
        "Version": "1",
        "EventId": round_.event_id,
        "a": ids,
        "c": context,
    }
    probs = round_.probabilities
    if probs is not None:
        if eligible is None and len(probs) == len(shape.arms):
            line["p"] = [probs[i - 1] for i in ids]
        else:
            by_arm = dict(zip(named or shape.arms, probs, strict=False))
            line["p"] = [float(by_arm.get(a, 0.0)) for a in order]
    return orjson.dumps(line)


def obp_record(round_: LoggedRound, shape: PolicyShape) -> dict[str, Any]:
    """One round in OBP's bandit-feedback fields."""
    if isinstance(round_.context, dict):
        zeros = [0.0] * shape.n_features
        context = [v for arm in shape.arms for v in round_.context.get(arm, zeros)]
    else:
        context = list(round_.context)
    dist = arm_distribution(round_, shape.arms)
    index = {a: i for i, a in enumerate(shape.arms)}
    named = eligible_names(round_, shape.arms)
    return {
        "event_id": round_.event_id,
        "timestamp": round_.created_at,
        "action": round_.arm_index,
        "reward": float(round_.reward),
        "pscore": round_.probability,
        "position": 0,
        "context": context,
        "action_dist": dist,
        "eligible": None if named is None else [index[a] for a in named],
    }


def lines(
    factory: sessionmaker[Session],
    shape: PolicyShape,
    fmt: str,
    start: datetime | None = None,
    end: datetime | None = None,
) -> Iterator[bytes]:
    """The log as newline-terminated lines of ``fmt`` (``dsjson`` or ``obp``)."""
    check_format(fmt)
    for round_ in rounds(factory, shape.policy_id, start, end, shape.page_rows):
        if fmt == "dsjson":
            line = dsjson_line(round_, shape)
            if line is None:
                continue
        else:
            line = orjson.dumps(obp_record(round_, shape))
        yield line + b"\n"


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise InvalidInput(f"unknown log format {fmt!r} (one of {', '.join(FORMATS)})")
    return fmt


def count_rounds(
    factory: sessionmaker[Session],
    policy_id: int,
    start: datetime | None = None,
    end: datetime | None = None,
) -> int:
    """How many rounds ``rounds`` yields (for files whose arrays are sized up front)."""
    query = (
        select(func.count())
        .select_from(DecisionRow)
        .join(RewardRow, RewardRow.decision_id == DecisionRow.id)
        .where(DecisionRow.policy_id == policy_id, RewardRow.quarantined.is_(None))
    )
    if start is not None:
        query = query.where(DecisionRow.created_at >= start)
    if end is not None:
        query = query.where(DecisionRow.created_at < end)
    with factory() as session:
        return int(session.scalar(query) or 0)


def bandit_log(
    factory: sessionmaker[Session],
    shape: PolicyShape,
    start: datetime | None = None,
    end: datetime | None = None,
) -> BanditLog:
    """The policy's rewarded rounds as a ``BanditLog`` (what ``caldec ope`` and the evaluation
    jobs read): contexts ``(n, d)`` or ``(n, K, d)``, the logged propensities (NaN before
    migration 0008), eligible arms and, where logged, the whole action distribution."""
    k, d = len(shape.arms), shape.n_features
    index = {a: i for i, a in enumerate(shape.arms)}
    contexts: list[Any] = []
    actions, rewards, pscores, events = [], [], [], []
    eligible: list[list[int] | None] = []
    dists: list[list[float] | None] = []
    per_arm = False
    for round_ in rounds(factory, shape.policy_id, start, end, shape.page_rows):
        if isinstance(round_.context, dict):
            per_arm = True
            zeros = [0.0] * d
            contexts.append([round_.context.get(a, zeros) for a in shape.arms])
        else:
            contexts.append(round_.context)
        actions.append(round_.arm_index)
        rewards.append(round_.reward)
        pscores.append(np.nan if round_.probability is None else round_.probability)
        events.append(round_.event_id)
        named = eligible_names(round_, shape.arms)
        eligible.append(None if named is None else [index[a] for a in named])
        dists.append(arm_distribution(round_, shape.arms))
    if not actions:
        raise InvalidInput(f"policy {shape.name!r} has no rewarded rounds in this range")
    if per_arm:  # a mix of shared and per-arm rows: the shared ones repeat for every arm
        contexts = [c if isinstance(c[0], list) else [c] * k for c in contexts]
    full = all(e is None for e in eligible)
    return BanditLog(
        contexts=np.asarray(contexts, dtype=np.float64),
        actions=np.asarray(actions, dtype=np.int64),
        rewards=np.asarray(rewards, dtype=np.float64),
        pscores=np.asarray(pscores, dtype=np.float64),
        n_actions=k,
        event_ids=events,
        action_names=list(shape.arms),
        eligible=None if full else eligible,
        action_dist=None if any(p is None for p in dists) else np.asarray(dists),
    ).check()
