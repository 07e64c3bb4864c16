"""Offline evaluations as background jobs (``POST /policies/{name}/evaluations``), like
Personalizer's offline evaluation: candidate settings run on the policy's own log.

A job is a row of ``evaluations``: ``queued`` when posted, ``running`` once a process claims it
(an atomic update, so with several server processes exactly one runs it), then ``done`` with
its result, ``failed`` with the reason, or ``cancelled`` (``DELETE``). The request is stored
with the log's end fixed at the time it was posted, so a job run again evaluates the same
rounds. The runner (``service/bandits/evaluation_runner.py``) beats every few seconds while a
job runs; one whose process died (no beat for ``STALE_SECONDS``) is queued again and rerun by
whichever process claims it next, so a restart loses no job.

Quotas are per policy, so that one policy (or one key limited to it) cannot hold up the others:

* at most ``CALDEC_MAX_EVALUATIONS_PER_POLICY`` unfinished (queued or running) jobs a policy;
* each process's runner takes the next job fairly: the oldest queued job of the policy with the
  fewest jobs running (in every process), and among those the policy this process served
  longest ago, so the jobs of several policies take turns whatever their queues' lengths;
* a job runs at most ``CALDEC_EVALUATION_TIMEOUT_SECONDS``: past it, it fails with an error
  saying it timed out;
* a cancelled job stops at its next check (between phases and every 1,000 rounds; the beat
  notices a cancel within ``BEAT_SECONDS``), and a result that comes after is discarded.
"""

from __future__ import annotations

import logging
from datetime import datetime
from typing import Any, cast

from sqlalchemy import CursorResult, func, select, update
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits.evaluation import EvaluationRequest
from caldec.service.bandits.tables import EvaluationRow, PolicyRow
from caldec.service.core.coordination import lock_policy
from caldec.service.core.db import utcnow
from caldec.service.core.errors import Conflict, InvalidInput, NotFound, QuotaExceeded
from caldec.service.core.schemas import iso_utc

log = logging.getLogger("caldec.bandits.evaluations")

MAX_UNFINISHED = 20  # per policy: CALDEC_MAX_EVALUATIONS_PER_POLICY's default
UNFINISHED = ("queued", "running")


def describe(row: EvaluationRow, policy: str) -> dict[str, Any]:
    return {
        "id": row.id,
        "policy": policy,
        "status": row.status,
        "request": row.request,
        "result": row.result,
        "error": row.error,
        "created_at": iso_utc(row.created_at),
        "finished_at": iso_utc(row.finished_at),
    }


def _policy(session: Session, name: str) -> PolicyRow:
    policy = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()
    if policy is None:
        raise NotFound(f"unknown policy {name!r}")
    return policy


def create(
    factory: sessionmaker[Session],
    name: str,
    request: EvaluationRequest,
    start: datetime | None,
    end: datetime | None,
    *,
    limit: int = MAX_UNFINISHED,
) -> dict[str, Any]:
    """Store a queued job (409 ``quota_exceeded`` when the policy has ``limit`` unfinished
    ones already; other policies' jobs do not count)."""
    with factory() as session:
        policy = _policy(session, name)
        lock_policy(session, policy.id)  # two posts at once cannot both take the last place
        unfinished = session.scalar(
            select(func.count())
            .select_from(EvaluationRow)
            .where(EvaluationRow.policy_id == policy.id, EvaluationRow.status.in_(UNFINISHED))
        )
        if int(unfinished or 0) >= limit:
            raise QuotaExceeded(
                f"policy {name!r} has {limit} evaluations queued or running, the most "
                "CALDEC_MAX_EVALUATIONS_PER_POLICY allows; wait for one to finish or cancel one"
            )
        stored = _with_policy_features(request, policy).model_dump(mode="json")
        stored["to"] = (end or utcnow()).isoformat()
        if start is not None:
            stored["from"] = start.isoformat()
        row = EvaluationRow(policy_id=policy.id, status="queued", request=stored)
        session.add(row)
        session.commit()
        return describe(row, name)


def _with_policy_features(request: EvaluationRequest, policy: PolicyRow) -> EvaluationRequest:
    """Hybrid candidates without ``arm_features`` take the policy's own (422 when the policy
    has none: it is not hybrid)."""
    rows = policy.config.arm_features
    candidates = []
    for spec in request.candidates:
        if spec.model == "hybrid" and spec.arm_features is None:
            if rows is None:
                raise InvalidInput(
                    f"candidate {spec.name!r} is hybrid: give its arm_features (policy "
                    f"{policy.name!r} is not hybrid, so it has none to lend)"
                )
            described = {arm: list(row) for arm, row in zip(policy.arms, rows, strict=True)}
            spec = spec.model_copy(update={"arm_features": described})
        candidates.append(spec)
    return request.model_copy(update={"candidates": candidates})


def _job(session: Session, name: str, job_id: int) -> EvaluationRow:
    policy = _policy(session, name)
    row = session.get(EvaluationRow, job_id)
    if row is None or row.policy_id != policy.id:  # another policy's job is as unknown
        raise NotFound(f"policy {name!r} has no evaluation {job_id}")
    return row


def get(factory: sessionmaker[Session], name: str, job_id: int) -> dict[str, Any]:
    with factory() as session:
        return describe(_job(session, name, job_id), name)


def cancel(factory: sessionmaker[Session], name: str, job_id: int) -> dict[str, Any]:
    """Cancel a queued or running job (``DELETE /policies/{name}/evaluations/{job_id}``): it
    becomes ``cancelled`` and leaves the policy's quota; a running one stops at its next check
    and its result, if any, is discarded. 404 for an unknown job or another policy's, 409 for
    a finished one."""
    with factory() as session:
        row = _job(session, name, job_id)
        cancelled = cast(
            CursorResult[Any],
            session.execute(
                update(EvaluationRow)
                .where(EvaluationRow.id == job_id, EvaluationRow.status.in_(UNFINISHED))
                .values(status="cancelled", finished_at=utcnow())
                .execution_options(synchronize_session=False)
            ),
        ).rowcount
        session.commit()
        session.refresh(row)
        if not cancelled:
            raise Conflict(f"evaluation {job_id} of policy {name!r} is already {row.status}")
        return describe(row, name)


def page(factory: sessionmaker[Session], name: str, limit: int = 100) -> list[dict[str, Any]]:
    """The policy's newest evaluations first."""
    with factory() as session:
        policy = _policy(session, name)
        rows = session.scalars(
            select(EvaluationRow)
            .where(EvaluationRow.policy_id == policy.id)
            .order_by(EvaluationRow.id.desc())
            .limit(limit)
        ).all()
        return [describe(row, name) for row in rows]
