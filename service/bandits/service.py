"""What the bandit endpoints do: create policies and choose arms (rewards: ``rewards.py``).

Durability rule: a decision is committed before its response is sent (through the group
committer on the HTTP path), and a reward is committed before the 200 goes out. The model learns
a reward under the policy's lock just before the commit (so a reward it cannot learn is refused
with nothing written) and is put back if the commit fails: once the lock is released the
in-memory state is always a replay of the committed log.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import orjson
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits import blobs, decision_log, events, repository, versions
from caldec.service.bandits.metrics import DECISIONS
from caldec.service.bandits.request_checks import eligible_arms, scored_context
from caldec.service.bandits.runtime import PolicyRuntime, Registry, load_runtime
from caldec.service.bandits.schemas import (
    ChooseArmRequest,
    ChooseArmResponse,
    ModelVersionOut,
    PolicyCounts,
    PolicyCreate,
    PolicyOut,
    RefitAttemptOut,
)
from caldec.service.bandits.tables import PolicyRow, RefitAttemptRow
from caldec.service.core.db import new_event_id, session_scope, utcnow
from caldec.service.core.errors import (
    Conflict,
    InvalidInput,
    NotFound,
    PolicyUnavailable,
    QuotaExceeded,
)


def model_bytes(n_arms: int, n_features: int, n_arm_features: int = 0) -> int:
    """Estimated memory of a policy's model: the ``A`` and ``A^-1`` stacks of float64, and a
    hybrid model's ``B`` stack and its three shared matrices (``d m`` square)."""
    shared = n_features * n_arm_features
    return 16 * n_arms * n_features**2 + 8 * n_arms * n_features * shared + 24 * shared**2


def _arm_feature_count(params: dict[str, Any] | None) -> int:
    rows = (params or {}).get("arm_features") or [[]]
    return len(rows[0])


def create_policy(
    factory: sessionmaker[Session],
    registry: Registry,
    request: PolicyCreate,
    *,
    max_policies: int | None = None,
    max_model_bytes: int | None = None,
    max_blob_bytes: int | None = None,
) -> PolicyOut:
    """Store a new policy with its initial model version and start serving it (409
    ``quota_exceeded`` past ``max_policies``, the memory budget ``max_model_bytes`` or the
    blob budget ``max_blob_bytes``)."""
    with session_scope(factory) as session:
        if repository.policy_by_name(session, request.name) is not None:
            raise Conflict(f"policy {request.name!r} already exists")
        if max_policies is not None and repository.policy_count(session) >= max_policies:
            raise QuotaExceeded(
                f"this database holds {max_policies} policies, the most CALDEC_MAX_POLICIES allows"
            )
        if max_model_bytes is not None:
            used = sum(
                model_bytes(len(p.arms), p.n_features, _arm_feature_count(p.params))
                for p in repository.all_sizes(session)
            )
            m = request.config(request.algorithm).n_arm_features
            new = model_bytes(len(request.arms), request.n_features, m)
            if used + new > max_model_bytes:
                raise QuotaExceeded(
                    f"this policy's model needs about {new / 2**20:.1f} MiB, more than is left "
                    f"of the {max_model_bytes / 2**20:.0f} MiB that CALDEC_MAX_MODEL_BYTES "
                    "allows for every policy together"
                )
        policy = PolicyRow(
            name=request.name,
            algorithm=request.algorithm,
            arms=list(request.arms),
            n_features=request.n_features,
            params=request.config(request.algorithm).to_stored(),
        )
        session.add(policy)
        try:
            session.flush()
            initial = versions.initial_version(policy)
            if max_blob_bytes is not None:
                size = len(initial.state) + len(initial.recalibrator or b"")
                blobs.check_blob_budget(session, size, max_blob_bytes, what="its first model")
            session.add(initial)
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict(f"policy {request.name!r} already exists") from exc
        registry.put(load_runtime(session, policy))
        return describe_policy(session, registry, policy)


def get_runtime(registry: Registry, name: str) -> PolicyRuntime:
    """The served policy; one created by another process is loaded on first use."""
    runtime = registry.get(name)
    if runtime is not None:
        return runtime
    if name in registry.unavailable:
        raise PolicyUnavailable(
            f"policy {name!r} could not be loaded ({registry.unavailable[name]}, see the "
            "server log); the other policies serve"
        )
    runtime = registry.load_named(name)
    if runtime is None:
        raise NotFound(f"unknown policy {name!r}")
    return runtime


def describe_policy(session: Session, registry: Registry, policy: PolicyRow) -> PolicyOut:
    counts = repository.counts(session, policy.id)
    held_out, in_sample = counts["held_out"], counts["in_sample"]
    latest = versions.latest_refit(session, policy.id)
    try:
        runtime: PolicyRuntime | None = get_runtime(registry, policy.name)
    except PolicyUnavailable:
        runtime = None
    if runtime is None:
        stored = versions.latest_version(session, policy.id)
        version, recalibrated, n_calibration, prequential = (
            0 if stored is None else stored.version,
            False,
            0,
            True,
        )
    else:
        version, n_calibration, prequential = (
            runtime.version,
            runtime.n_calibration,
            runtime.serving.prequential,
        )
        recalibrated = bool(getattr(runtime.model, "is_recalibrated", lambda: False)())
    return PolicyOut(
        name=policy.name,
        algorithm=policy.algorithm,
        arms=list(policy.arms),
        n_features=policy.n_features,
        params=dict(policy.params),
        model_version=version,
        recalibrated=recalibrated,
        status=(
            "unavailable"
            if runtime is None
            else "archived"
            if policy.config.archived
            else "serving"
        ),
        unavailable_reason=registry.unavailable.get(policy.name) if runtime is None else None,
        counts=PolicyCounts(
            decisions=counts["decisions"],
            rewards=held_out + in_sample,
            calibration_rewards=n_calibration,
            training_rewards=in_sample + (held_out if prequential else 0),  # legacy
            quarantined_rewards=counts["quarantined"],
        ),
        calibration=None if latest is None else {"model_version": latest.version, **latest.metrics},
        created_at=policy.created_at,
        last_decision_at=counts["last_decision_at"],
    )


def policy_out(factory: sessionmaker[Session], registry: Registry, name: str) -> PolicyOut:
    with session_scope(factory) as session:
        policy = repository.policy_by_name(session, name)
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        return describe_policy(session, registry, policy)


def list_policies(
    factory: sessionmaker[Session],
    registry: Registry,
    *,
    after: int = 0,
    limit: int = 100,
    allowed: frozenset[str] | None = None,
    archived: bool = False,
) -> tuple[list[PolicyOut], int | None]:
    """A page of policies (ids above ``after``) that the key may see (archived ones only with
    ``archived``), and the cursor of the next page (``None`` on the last)."""
    with session_scope(factory) as session:
        rows, cursor = _page(
            repository.policy_page(session, after, limit + 1, allowed), limit, "id"
        )
        page = [
            describe_policy(session, registry, p) for p in rows if archived or not p.config.archived
        ]
        return page, cursor


def _page(rows: Sequence[Any], limit: int, key: str) -> tuple[Sequence[Any], int | None]:
    """``limit + 1`` rows fetched: the page, and the cursor (``key`` of its last row) when more
    follow."""
    if len(rows) <= limit:
        return rows, None
    return rows[:limit], int(getattr(rows[limit - 1], key))


def list_versions(
    factory: sessionmaker[Session],
    registry: Registry,
    name: str,
    *,
    after: int = 0,
    limit: int = 100,
    newest_first: bool = False,
) -> tuple[list[ModelVersionOut], int | None]:
    runtime = get_runtime(registry, name)
    with session_scope(factory) as session:
        rows, cursor = _page(
            versions.page(session, runtime.policy_id, after, limit + 1, newest_first),
            limit,
            "version",
        )
        out = [ModelVersionOut.model_validate(v, from_attributes=True) for v in rows]
        return out, cursor


def list_refits(
    factory: sessionmaker[Session],
    name: str,
    *,
    after: int = 0,
    limit: int = 100,
) -> tuple[list[RefitAttemptOut], int | None]:
    """A page of a policy's refit attempts, the newest first (``after``: below that id); read
    from the database alone (a policy whose model cannot be loaded still lists them)."""
    with session_scope(factory) as session:
        policy = repository.policy_by_name(session, name)
        if policy is None:
            raise NotFound(f"unknown policy {name!r}")
        where = [RefitAttemptRow.policy_id == policy.id]
        if after > 0:
            where.append(RefitAttemptRow.id < after)
        query = select(RefitAttemptRow).where(*where).order_by(RefitAttemptRow.id.desc())
        rows, cursor = _page(session.scalars(query.limit(limit + 1)).all(), limit, "id")
        return [
            RefitAttemptOut(
                id=r.id,
                accepted=r.accepted,
                model_version=r.model_version,
                log_position=r.log_position,
                n_calibration=r.n_calibration,
                calibration_error_before=r.metrics.get("calibration_error_serving"),
                calibration_error_candidate=r.metrics.get("calibration_error_candidate"),
                metrics=r.metrics,
                created_at=r.created_at,
            )  # fmt: skip
            for r in rows
        ], cursor


def request_sha(request: ChooseArmRequest) -> str:
    """The fingerprint of a ``/choose-arm`` request as sent (its policy is the row's): what a
    retry must repeat to get the stored decision back."""
    sent = {
        "context": request.context,
        "contexts": request.contexts,
        "arms": request.arms,
        "excluded_arms": request.excluded_arms,
    }
    try:
        raw = orjson.dumps(sent, option=orjson.OPT_SORT_KEYS)
    except TypeError:  # an integer past 64 bits in a named context (refused later, or not)
        raw = json.dumps(sent, sort_keys=True, default=str).encode()
    return hashlib.sha256(raw).hexdigest()


def replay_after_refusal(
    factory: sessionmaker[Session], registry: Registry, request: ChooseArmRequest
) -> dict[str, Any] | None:
    """A request that cannot be decided now (archived policy, arms retired) may be a retry of
    one logged before: its stored answer, else ``None`` (the refusal stands)."""
    if request.event_id is None:
        return None
    runtime = registry.get(request.policy)
    if runtime is None:
        return None
    return events.replay_of(factory, runtime.policy_id, request.event_id, request_sha(request))


def decide(registry: Registry, request: ChooseArmRequest) -> tuple[dict[str, Any], dict[str, Any]]:
    """Score every arm and pick one: the decision row to log, and the answer (a
    ``ChooseArmResponse`` as a plain dict) to send once the row is durable."""
    runtime = get_runtime(registry, request.policy)
    event_id = request.event_id or new_event_id()

    with runtime.lock:  # the arms, the model and the version read together (arms can change)
        if runtime.config.archived:
            raise Conflict(
                f"policy {request.policy!r} is archived; POST /policies/{request.policy}/"
                "unarchive serves it again"
            )
        eligible = eligible_arms(runtime, request)
        stored, x = scored_context(runtime, request, eligible)
        choice, scores = runtime.choose(x, event_id, eligible)
        version = runtime.version
        arms = runtime.arms
    arm = choice.arm
    columns = [scores.mean.tolist(), scores.std.tolist(), scores.ucb.tolist()]
    keys = ["mean", "std", "ucb"]
    if scores.expected is not None and scores.forecast_std is not None:
        # CalLinUCB: the forecast logged here is the reward's prequential calibration point
        columns += [scores.expected.tolist(), scores.forecast_std.tolist()]
        keys += ["expected", "forecast_std"]
    score_rows = [
        {"arm": name, **dict(zip(keys, values, strict=True))}
        for name, *values in zip(arms, *columns, strict=True)
    ]
    probabilities = choice.probabilities.tolist()
    names = None
    if eligible is not None:  # only the eligible arms were scored for this request
        score_rows = [score_rows[i] for i in eligible]
        probabilities = [probabilities[i] for i in eligible]
        names = [arms[i] for i in eligible]
    shown = [{**row, "probability": p} for row, p in zip(score_rows, probabilities, strict=True)]
    decision = {
        "event_id": event_id,
        "policy_id": runtime.policy_id,
        "context": stored,
        "arm": arms[arm],
        "arm_index": arm,
        "scores": score_rows,
        "model_version": version,
        "is_calibration": False,  # nothing is withheld from the regression (since migration 0005)
        "created_at": utcnow(),
        "settled": None if runtime.rules.window is None else False,
        "probability": choice.probability,
        "eligible": names,
        "probabilities": probabilities,
        "request_sha": None if request.event_id is None else request_sha(request),
    }
    answer = {
        "event_id": event_id,
        "arm": arms[arm],
        "probability": choice.probability,
        "model_version": version,
        "scores": shown,
    }
    return decision, answer


def choose_arm(
    factory: sessionmaker[Session], registry: Registry, request: ChooseArmRequest
) -> ChooseArmResponse:
    """Decide and log the decision in its own transaction, then answer (no group commit)."""
    try:
        decision, answer = decide(registry, request)
    except (Conflict, InvalidInput):
        replay = replay_after_refusal(factory, registry, request)
        if replay is None:
            raise
        raise Replayed(replay) from None
    try:
        decision_log.write_now(factory, decision)
    except Conflict:
        if request.event_id is None:
            raise
        raise Replayed(events.stored_answer(factory, decision)) from None
    DECISIONS.labels(request.policy, answer["arm"]).inc()
    return ChooseArmResponse.model_validate(answer)


class Replayed(Exception):  # noqa: N818 - not an error: the stored answer of a retry
    """A retried request's stored answer (``service/bandits/events.py``)."""

    def __init__(self, answer: dict[str, Any]) -> None:
        super().__init__("replayed")
        self.answer = answer
