"""What the bandit endpoints do: create policies, choose arms, record rewards.

Durability rule: a decision is committed before its response is built, and a reward is
committed before the model learns from it and before the 200 goes out. The model is updated
only after the commit, under the policy's lock, so the in-memory state is always a replay of the
committed log.
"""

from __future__ import annotations

import logging
import uuid
from collections import defaultdict
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.split import in_calibration_set, tie_break_seed
from service.bandits import refit, repository
from service.bandits.runtime import PolicyRuntime, Registry, initial_version, load_runtime
from service.bandits.schemas import (
    ArmScore,
    ChooseArmRequest,
    ChooseArmResponse,
    ModelVersionOut,
    PolicyCounts,
    PolicyCreate,
    PolicyOut,
    RewardEvent,
    RewardResponse,
    RewardResult,
)
from service.bandits.tables import DecisionRow, PolicyRow, RewardRow, utcnow
from service.db import insert_event_row, session_scope
from service.errors import Conflict, Forbidden, InvalidInput, NotFound, RefitUnavailable
from service.metrics import DECISIONS, REWARDS

log = logging.getLogger("caldec.rewards")


def create_policy(
    factory: sessionmaker[Session], registry: Registry, request: PolicyCreate
) -> PolicyOut:
    """Store a new policy with its initial model version and start serving it."""
    with session_scope(factory) as session:
        if repository.policy_by_name(session, request.name) is not None:
            raise Conflict(f"policy {request.name!r} already exists")
        policy = PolicyRow(
            name=request.name,
            algorithm=request.algorithm,
            arms=list(request.arms),
            n_features=request.n_features,
            params=request.resolved_params(),
        )
        session.add(policy)
        try:
            session.flush()
            session.add(initial_version(policy))
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict(f"policy {request.name!r} already exists") from exc
        registry.put(load_runtime(session, policy))
        return describe_policy(session, registry, policy)


def get_runtime(registry: Registry, name: str) -> PolicyRuntime:
    runtime = registry.get(name)
    if runtime is None:
        raise NotFound(f"unknown policy {name!r}")
    return runtime


def describe_policy(session: Session, registry: Registry, policy: PolicyRow) -> PolicyOut:
    runtime = get_runtime(registry, policy.name)
    counts = repository.counts(session, policy.id)
    held_out, in_sample = counts["held_out"], counts["in_sample"]
    latest = repository.latest_refit(session, policy.id)
    return PolicyOut(
        name=policy.name,
        algorithm=policy.algorithm,
        arms=list(policy.arms),
        n_features=policy.n_features,
        params=dict(policy.params),
        model_version=runtime.version,
        recalibrated=bool(getattr(runtime.model, "is_recalibrated", lambda: False)()),
        counts=PolicyCounts(
            decisions=counts["decisions"],
            rewards=held_out + in_sample,
            calibration_rewards=runtime.n_calibration,
            training_rewards=in_sample + (held_out if runtime.prequential else 0),
        ),
        calibration=None if latest is None else {"model_version": latest.version, **latest.metrics},
        created_at=policy.created_at,
    )


def policy_out(factory: sessionmaker[Session], registry: Registry, name: str) -> PolicyOut:
    with session_scope(factory) as session:
        policy = repository.policy_by_name(session, name)
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        return describe_policy(session, registry, policy)


def list_policies(factory: sessionmaker[Session], registry: Registry) -> list[PolicyOut]:
    with session_scope(factory) as session:
        return [
            describe_policy(session, registry, p)
            for p in repository.all_policies(session)
            if registry.get(p.name) is not None
        ]


def list_versions(
    factory: sessionmaker[Session], registry: Registry, name: str
) -> list[ModelVersionOut]:
    runtime = get_runtime(registry, name)
    with session_scope(factory) as session:
        return [
            ModelVersionOut(
                version=v.version,
                reason=v.reason,
                log_position=v.log_position,
                n_calibration=v.n_calibration,
                metrics=v.metrics,
                created_at=v.created_at,
            )
            for v in repository.versions(session, runtime.policy_id)
        ]


def _context(runtime: PolicyRuntime, request: ChooseArmRequest) -> tuple[Any, np.ndarray[Any, Any]]:
    """The context as stored (JSON) and as scored (array), after checking its shape."""
    d = runtime.n_features
    if request.context is not None:
        if len(request.context) != d:
            raise InvalidInput(f"context has {len(request.context)} values, policy expects {d}")
        return list(request.context), np.asarray(request.context, dtype=np.float64)
    contexts = request.contexts or {}
    unknown = sorted(set(contexts) - set(runtime.arms))
    if unknown:
        raise InvalidInput(f"unknown arm(s) in contexts: {', '.join(unknown)}")
    missing = [arm for arm in runtime.arms if arm not in contexts]
    if missing:
        raise InvalidInput(f"contexts is missing arm(s): {', '.join(missing)}")
    bad = [arm for arm in runtime.arms if len(contexts[arm]) != d]
    if bad:
        raise InvalidInput(f"contexts for {', '.join(bad)} must have {d} values")
    stored = {arm: list(contexts[arm]) for arm in runtime.arms}
    return stored, np.array([stored[arm] for arm in runtime.arms], dtype=np.float64)


def choose_arm(
    factory: sessionmaker[Session], registry: Registry, request: ChooseArmRequest
) -> ChooseArmResponse:
    """Score every arm, pick one, log the decision durably, then answer."""
    runtime = get_runtime(registry, request.policy)
    stored, x = _context(runtime, request)
    event_id = request.event_id or uuid.uuid4().hex

    def tie_breaker() -> np.random.Generator:
        return np.random.default_rng(tie_break_seed(runtime.name, event_id, runtime.params["seed"]))

    with runtime.lock:
        arm, scores = runtime.model.select(x, tie_breaker)
        version = runtime.version
    score_rows = [
        ArmScore(arm=name, mean=float(m), std=float(s), ucb=float(u))
        for name, m, s, u in zip(runtime.arms, scores.mean, scores.std, scores.ucb, strict=True)
    ]
    decision = {
        "event_id": event_id,
        "policy_id": runtime.policy_id,
        "context": stored,
        "arm": runtime.arms[arm],
        "arm_index": arm,
        "scores": [s.model_dump() for s in score_rows],
        "model_version": version,
        "is_calibration": in_calibration_set(
            runtime.name, event_id, float(runtime.params["calibration_fraction"])
        ),
        "created_at": utcnow(),
    }
    insert_event_row(factory, DecisionRow.__table__, decision, event_id)
    DECISIONS.labels(runtime.name).inc()
    return ChooseArmResponse(
        event_id=event_id, arm=runtime.arms[arm], model_version=version, scores=score_rows
    )


def _used_for(runtime: PolicyRuntime, is_calibration: bool) -> str:
    if runtime.prequential and runtime.recalibrates:
        return "both"
    return "calibration" if is_calibration else "training"


def record_rewards(
    factory: sessionmaker[Session],
    registry: Registry,
    events: list[RewardEvent],
    max_events: int,
    allowed_policies: frozenset[str] | None = None,
) -> RewardResponse:
    """Log rewards (all or none of a batch), then let each policy learn from them.

    With ``allowed_policies`` (a restricted API key), events of other policies give 403 and
    nothing is written.
    """
    if len(events) > max_events:
        raise InvalidInput(f"at most {max_events} events per request")
    values: dict[str, float] = {}
    for item in events:
        if item.event_id in values and values[item.event_id] != item.reward:
            raise Conflict(f"event {item.event_id!r} appears twice with different rewards")
        values[item.event_id] = item.reward
    ids = list(values)
    with session_scope(factory) as session:
        decisions = repository.decisions_by_event(session, ids)
        unknown = [e for e in ids if e not in decisions]
        if unknown:
            raise NotFound(f"unknown event(s): {', '.join(unknown[:10])}")
        by_policy: dict[int, list[DecisionRow]] = defaultdict(list)
        for event_id in ids:
            by_policy[decisions[event_id].policy_id].append(decisions[event_id])
        runtimes = {r.policy_id: r for r in registry.all() if r.policy_id in by_policy}
        missing = [pid for pid in by_policy if pid not in runtimes]
        if missing:
            raise NotFound("the policy of some events is not served by this process")
        if allowed_policies is not None:
            denied = sorted(r.name for r in runtimes.values() if r.name not in allowed_policies)
            if denied:
                raise Forbidden(f"this key may not use policy {denied[0]!r}")
        ordered = sorted(runtimes.values(), key=lambda r: r.policy_id)
        for runtime in ordered:
            runtime.lock.acquire()
        try:
            response = _record_locked(session, runtimes, decisions, values, ids)
            for item in response.results:
                policy = runtimes[decisions[item.event_id].policy_id].name
                REWARDS.labels(policy, item.status).inc()
            for runtime in ordered:
                _inline_refit(factory, runtime)
            return response
        finally:
            for runtime in reversed(ordered):
                runtime.lock.release()


def _inline_refit(factory: sessionmaker[Session], runtime: PolicyRuntime) -> None:
    """Refit now for ``refit_mode="inline"`` policies that reached ``refit_every_n``."""
    if (
        runtime.recalibrates
        and runtime.params.get("refit_mode") == "inline"
        and runtime.pending_calibration >= int(runtime.params["refit_every_n"])
    ):
        try:
            refit.refit(factory, runtime)
        except RefitUnavailable as exc:
            log.info("inline refit of %s skipped: %s", runtime.name, exc.message)
        except Exception:  # the rewards are recorded; a failed refit must not fail the request
            log.exception("inline refit of %s failed; serving model unchanged", runtime.name)


def _record_locked(
    session: Session,
    runtimes: dict[int, PolicyRuntime],
    decisions: dict[str, DecisionRow],
    values: dict[str, float],
    ids: list[str],
) -> RewardResponse:
    existing = repository.rewards_by_decision(session, [d.id for d in decisions.values()])
    results: list[RewardResult] = []
    new_rows: list[tuple[RewardRow, DecisionRow]] = []
    for event_id in ids:
        decision = decisions[event_id]
        runtime = runtimes[decision.policy_id]
        used = _used_for(runtime, decision.is_calibration)
        prior = existing.get(decision.id)
        if prior is not None:
            if prior.reward != values[event_id]:
                raise Conflict(
                    f"event {event_id!r} already has reward {prior.reward}, not {values[event_id]}"
                )
            results.append(RewardResult(event_id=event_id, status="duplicate", used_for=used))
            continue
        row = RewardRow(
            decision_id=decision.id, policy_id=decision.policy_id, reward=values[event_id]
        )
        session.add(row)
        new_rows.append((row, decision))
        results.append(RewardResult(event_id=event_id, status="recorded", used_for=used))
    if new_rows:
        try:
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict("a reward for one of these events was recorded concurrently") from exc
    for row, decision in sorted(new_rows, key=lambda pair: pair[0].id):
        runtimes[decision.policy_id].apply_reward(
            row.id, decision.arm_index, decision.context, row.reward, decision.is_calibration
        )
    accepted = len(new_rows)
    return RewardResponse(accepted=accepted, duplicates=len(results) - accepted, results=results)
