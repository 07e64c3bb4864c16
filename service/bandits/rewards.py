"""Rewards: the webhook's write path (the settling of reward windows: ``settling.py``).

What the learner learns for an event is one row in ``rewards`` (its id is the log position):

- no window (the default): the first reward that arrives, whenever it arrives;
- ``reward_window_seconds``: a reward counts only if it arrives within the window after the
  decision; a later one is stored in ``reward_messages`` as ``late`` (logged, not learned);
- ``multiple_rewards="earliest"`` (default): the first reward counts; the same value again is a
  duplicate, a different value is 409; ``"sum"``: rewards (told apart by ``reward_id``) are kept
  as ``part`` messages and their sum is learned when the window closes;
- ``default_reward``: learned for an event that got no reward by the time its window closed.

Ordering: a policy's rewards are written under its runtime lock (one process) and the
coordination's ordering lock (several), so ids commit in order and a replay of ``rewards`` by id
is exactly what the learner saw. ``now`` is read under those locks, so a reward and the settling
of its window cannot both win.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import datetime, timedelta

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.errors import ModelInputError
from caldec.service.bandits import refit, repository, versions
from caldec.service.bandits.metrics import REWARDS, count_learned
from caldec.service.bandits.runtime import PolicyRuntime, Registry, reload_into
from caldec.service.bandits.schemas import (
    RewardEvent,
    RewardResponse,
    RewardResult,
    RewardStatus,
    UsedFor,
)
from caldec.service.bandits.tables import DecisionRow, RewardMessageRow, RewardRow
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import session_scope, utcnow
from caldec.service.core.errors import (
    Conflict,
    InvalidInput,
    NotFound,
    QuotaExceeded,
    RefitUnavailable,
)
from caldec.service.core.schemas import as_utc

log = logging.getLogger("caldec.rewards")


def _used_for(runtime: PolicyRuntime, is_calibration: bool) -> UsedFor:
    if not runtime.trains_on(is_calibration):
        return "calibration"  # a legacy withheld event (before migration 0005)
    return "both" if runtime.recalibrates else "training"


@contextmanager
def reward_locks(
    runtimes: list[PolicyRuntime], coordination: Coordination, session: Session
) -> Iterator[None]:
    """The runtime locks (in policy order) and the database ordering lock, until the commit."""
    with ExitStack() as stack:
        for runtime in sorted(runtimes, key=lambda r: r.policy_id):
            stack.enter_context(runtime.lock)
        stack.enter_context(coordination.ordering(session, [r.policy_id for r in runtimes]))
        yield


def record_rewards(
    factory: sessionmaker[Session],
    registry: Registry,
    coordination: Coordination,
    events: list[RewardEvent],
    max_events: int,
    allowed_policies: frozenset[str] | None = None,
    max_parts: int | None = None,
    max_blob_bytes: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> RewardResponse:
    """Log rewards (all or none of a batch); in single mode the model learns them at once.

    Event ids are unique per policy: an event names its policy, or its id is resolved among
    the policies the key may use (``allowed_policies``; every policy in open mode). An id that
    no such policy uses is a 404, exactly as for an id nobody uses (a restricted key learns
    nothing of other policies' ids); one used by several is a 409 asking to name the policy.
    ``max_parts``: the most reward messages (``part`` and ``late``) one event may hold.
    """
    if len(events) > max_events:
        raise InvalidInput(f"at most {max_events} events per request")
    ids = list(dict.fromkeys(item.event_id for item in events))
    with session_scope(factory) as session:
        candidates = repository.decisions_by_event(session, ids)
        decisions, values = _resolve(events, candidates, allowed_policies)
        runtimes = _runtimes_of(session, registry, decisions, values)
        with reward_locks(list(runtimes.values()), coordination, session):
            for decision in decisions.values():  # an arm added by another process, not loaded
                runtime = runtimes[decision.policy_id]
                if decision.arm_index >= runtime.model.config.n_arms:
                    reload_into(session, runtime, replay=not coordination.elected)
            response, learned = _record_locked(session, runtimes, decisions, values, max_parts)
            learned.sort(key=lambda pair: pair[0].id)  # log order (ids from the flush)
            saved = _learn_or_refuse(runtimes, learned)
            try:
                if learned or response.accepted:
                    session.commit()
            except BaseException as exc:
                for runtime, checkpoint in saved:
                    runtime.restore(checkpoint)
                session.rollback()
                if isinstance(exc, IntegrityError):
                    raise Conflict(
                        "a reward for one of these events was logged concurrently"
                    ) from exc
                raise
            if not coordination.learns_inline:  # the learner applies them from the log
                for runtime, checkpoint in saved:
                    runtime.restore(checkpoint)
        if coordination.learns_inline:  # after the locks: a refit takes its own lock first
            for runtime in sorted(runtimes.values(), key=lambda r: r.policy_id):
                _inline_refit(factory, runtime, max_blob_bytes)
        for result in response.results:
            REWARDS.labels(result.policy or "", result.status).inc()
        for reward_row, decision in learned:
            count_learned(runtimes[decision.policy_id].name, decision.arm, reward_row.reward)
        return response


def _runtimes_of(
    session: Session,
    registry: Registry,
    decisions: dict[int, DecisionRow],
    values: dict[tuple[int, str], float],
) -> dict[int, PolicyRuntime]:
    """The runtime of each decision's policy, by policy id, once every reward is checked
    against its policy's reward rules (a 422 naming the event otherwise)."""
    runtimes: dict[int, PolicyRuntime] = {}
    for decision in decisions.values():
        if decision.policy_id not in runtimes:
            runtime = registry.by_id(session, decision.policy_id)
            if runtime is None:
                raise NotFound("the policy of some events is not served by this process")
            runtimes[decision.policy_id] = runtime
    for (decision_id, _), value in values.items():
        decision = decisions[decision_id]
        runtime = runtimes[decision.policy_id]
        reason = runtime.rules.reward_error(value)
        if reason is not None:
            raise InvalidInput(f"policy {runtime.name!r} {reason} (event {decision.event_id!r})")
    return runtimes


def _resolve(
    events: list[RewardEvent],
    candidates: dict[str, list[tuple[DecisionRow, str]]],
    allowed: frozenset[str] | None,
) -> tuple[dict[int, DecisionRow], dict[tuple[int, str], float]]:
    """Each event's decision among those the key may see, and the rewards by (decision,
    ``reward_id``). Unknown and invisible ids are one 404 (listing the ids as given);
    an id that several visible policies use, with no policy named, is a 409."""
    decisions: dict[int, DecisionRow] = {}
    values: dict[tuple[int, str], float] = {}
    unknown: list[str] = []
    for item in events:
        visible = [
            d
            for d, name in candidates.get(item.event_id, ())
            if (allowed is None or name in allowed) and item.policy in (None, name)
        ]
        if not visible:
            if item.event_id not in unknown:
                unknown.append(item.event_id)
            continue
        if len(visible) > 1:
            raise Conflict(
                f"event id {item.event_id!r} is used by {len(visible)} of the policies this key "
                "may use; name the event's policy ('policy' in the body or in each event)"
            )
        decision = visible[0]
        decisions[decision.id] = decision
        key = (decision.id, item.reward_id or "")
        if key in values and values[key] != item.reward:
            raise Conflict(f"event {item.event_id!r} appears twice with different rewards")
        values[key] = item.reward
    if unknown:
        raise NotFound(f"unknown event(s): {', '.join(unknown[:10])}")
    return decisions, values


def _learn_or_refuse(
    runtimes: dict[int, PolicyRuntime], learned: list[tuple[RewardRow, DecisionRow]]
) -> list[tuple[PolicyRuntime, tuple[object, ...]]]:
    """Learn the new rows before they are committed, all or nothing: if the model cannot learn
    one (its state would stop being finite), every runtime is put back and the request is a
    422 with nothing written. Returns the checkpoints, to undo the learning if the commit
    fails (and, on an elected follower, always: its learner learns from the log)."""
    arms: dict[int, set[int]] = defaultdict(set)
    for _, decision in learned:
        arms[decision.policy_id].add(decision.arm_index)
    saved = [(runtimes[pid], runtimes[pid].checkpoint(sorted(a))) for pid, a in arms.items()]
    for row, decision in learned:
        try:
            runtimes[decision.policy_id].apply_reward(
                row.id, decision.arm_index, decision.context, row.reward, decision.is_calibration
            )
        except ModelInputError as exc:
            for runtime, checkpoint in saved:
                runtime.restore(checkpoint)
            raise InvalidInput(f"event {decision.event_id!r}: {exc}") from exc
    return saved


def _record_locked(
    session: Session,
    runtimes: dict[int, PolicyRuntime],
    decisions: dict[int, DecisionRow],
    values: dict[tuple[int, str], float],
    max_parts: int | None = None,
) -> tuple[RewardResponse, list[tuple[RewardRow, DecisionRow]]]:
    decision_ids = [d.id for d in decisions.values()]
    learned_rows = repository.rewards_by_decision(session, decision_ids)
    windowed = any(r.rules.window is not None for r in runtimes.values())
    messages = repository.messages_by_decision(session, decision_ids) if windowed else {}
    held: dict[int, int] = defaultdict(int)  # messages per event, to bound them
    for decision_id, _ in messages:
        held[decision_id] += 1
    now = utcnow()
    results: list[RewardResult] = []
    learned: list[tuple[RewardRow, DecisionRow]] = []
    for (decision_id, key), value in values.items():
        decision = decisions[decision_id]
        runtime = runtimes[decision.policy_id]
        rules = runtime.rules
        status: RewardStatus = _classify(
            decision, rules.window, learned_rows, messages, key, value, now
        )
        if status == "duplicate":
            pass
        elif status == "recorded" and rules.combine == "sum":
            status = "pending"
            _bound_parts(decision, held, max_parts)
            _add_message(session, messages, decision, key, value, "part")
        elif status == "recorded":
            # the source is set here, not left to the column default (applied only at the
            # flush): a second reward of this event in the same batch must see it
            row = RewardRow(
                decision_id=decision.id,
                policy_id=decision.policy_id,
                reward=value,
                source="webhook",
            )
            session.add(row)
            learned_rows[decision.id] = row
            learned.append((row, decision))
        else:
            _bound_parts(decision, held, max_parts)
            _add_message(session, messages, decision, key, value, "late")
        # a late reward is logged, not learned: it is used for nothing (and says so)
        used_for = None if status == "late" else _used_for(runtime, decision.is_calibration)
        results.append(
            RewardResult(
                event_id=decision.event_id, policy=runtime.name, status=status, used_for=used_for
            )
        )
    if learned:
        session.flush()  # assigns the ids (log positions) in this order
    new = sum(1 for r in results if r.status != "duplicate")
    late = sum(1 for r in results if r.status == "late")
    return (
        RewardResponse(accepted=new, duplicates=len(results) - new, late=late, results=results),
        learned,
    )


def _bound_parts(decision: DecisionRow, held: dict[int, int], max_parts: int | None) -> None:
    """Count one more message of ``decision``; 409 ``quota_exceeded`` past ``max_parts`` (the
    batch then writes nothing)."""
    held[decision.id] += 1
    if max_parts is not None and held[decision.id] > max_parts:
        raise QuotaExceeded(
            f"event {decision.event_id!r} holds {max_parts} reward messages, the most one event "
            "may hold (CALDEC_MAX_REWARD_PARTS)"
        )


def _classify(
    decision: DecisionRow,
    window: float | None,
    learned_rows: dict[int, RewardRow],
    messages: dict[tuple[int, str], RewardMessageRow],
    key: str,
    value: float,
    now: datetime,
) -> RewardStatus:
    """duplicate, recorded (learnable now) or late; raises Conflict for a changed value."""
    event_id = decision.event_id
    message = messages.get((decision.id, key))
    if message is not None:
        if message.reward != value:
            raise Conflict(f"event {event_id!r} already has reward {message.reward}, not {value}")
        return "duplicate"
    prior = learned_rows.get(decision.id)
    if prior is not None and prior.source == "webhook":
        if prior.reward != value:
            raise Conflict(f"event {event_id!r} already has reward {prior.reward}, not {value}")
        return "duplicate"
    if window is not None and (
        prior is not None or now > as_utc(decision.created_at) + timedelta(seconds=window)
    ):
        return "late"
    return "recorded"


def _add_message(
    session: Session,
    messages: dict[tuple[int, str], RewardMessageRow],
    decision: DecisionRow,
    key: str,
    value: float,
    kind: str,
) -> None:
    row = RewardMessageRow(
        decision_id=decision.id,
        policy_id=decision.policy_id,
        reward_key=key,
        reward=value,
        kind=kind,
        created_at=utcnow(),
    )
    session.add(row)
    messages[(decision.id, key)] = row


def _inline_refit(factory: sessionmaker[Session], runtime: PolicyRuntime, budget: int) -> None:
    """Refit now for ``refit_mode="inline"`` policies that reached ``refit_every_n``."""
    if runtime.inline_refit_due():
        try:
            refit.run_refit(factory, runtime, budget)
        except RefitUnavailable as exc:
            log.info("inline refit of %s skipped: %s", runtime.name, exc.message)
        except Exception:  # the rewards are recorded; a failed refit must not fail the request
            log.exception("inline refit of %s failed; serving model unchanged", runtime.name)
