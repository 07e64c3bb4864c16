"""Offline evaluations as background jobs (``POST /policies/{name}/evaluations``), like
Personalizer's offline evaluation: candidate settings run on the policy's own log.

A job is a row of ``evaluations``: ``queued`` when posted, ``running`` once a process claims it
(an atomic update, so with several server processes exactly one runs it), then ``done`` with
its result or ``failed`` with the reason. The request is stored with the log's end fixed at the
time it was posted, so a job run again evaluates the same rounds. A running job beats every few
seconds; one whose process died (no beat for ``STALE_SECONDS``) is queued again and rerun by
whichever process claims it next, so a restart loses no job.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import CursorResult, func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.errors import ModelInputError
from caldec.service.bandits import export
from caldec.service.bandits.evaluation import EvaluationRequest, evaluate_log
from caldec.service.bandits.tables import EvaluationRow, PolicyRow
from caldec.service.db import utcnow
from caldec.service.errors import NotFound, QuotaExceeded, ServiceError
from caldec.service.schemas import iso_utc

log = logging.getLogger("caldec.bandits.evaluations")

STALE_SECONDS = 120.0
BEAT_SECONDS = 5.0
SCAN_SECONDS = 30.0
MAX_UNFINISHED = 20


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
) -> dict[str, Any]:
    """Store a queued job (409 ``quota_exceeded`` past ``MAX_UNFINISHED`` unfinished ones)."""
    with factory() as session:
        policy = _policy(session, name)
        unfinished = session.scalar(
            select(func.count())
            .select_from(EvaluationRow)
            .where(EvaluationRow.status.in_(("queued", "running")))
        )
        if int(unfinished or 0) >= MAX_UNFINISHED:
            raise QuotaExceeded(
                f"{MAX_UNFINISHED} evaluations are queued or running; wait for one to finish"
            )
        stored = request.model_dump(mode="json")
        stored["to"] = (end or utcnow()).isoformat()
        if start is not None:
            stored["from"] = start.isoformat()
        row = EvaluationRow(policy_id=policy.id, status="queued", request=stored)
        session.add(row)
        session.commit()
        return describe(row, name)


def get(factory: sessionmaker[Session], name: str, job_id: int) -> dict[str, Any]:
    with factory() as session:
        policy = _policy(session, name)
        row = session.get(EvaluationRow, job_id)
        if row is None or row.policy_id != policy.id:
            raise NotFound(f"policy {name!r} has no evaluation {job_id}")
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


class EvaluationRunner:
    """One thread per process that runs claimed jobs one at a time."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self.factory = factory
        self._queue: queue.Queue[int | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="caldec-evaluations", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5)

    def submit(self, job_id: int) -> None:
        self._queue.put(job_id)

    def _loop(self) -> None:
        self._requeue_stale()
        while True:
            try:
                job_id = self._queue.get(timeout=SCAN_SECONDS)
            except queue.Empty:
                self._requeue_stale()
                continue
            if job_id is None:
                return
            try:
                self.run(job_id)
            except Exception:  # a job's failure is stored by run; this is the database's
                log.exception("evaluation %s could not be run", job_id)

    def _requeue_stale(self) -> None:
        """Queue again the jobs whose process stopped beating, then pick up queued ones."""
        try:
            with self.factory() as session:
                cutoff = utcnow() - timedelta(seconds=STALE_SECONDS)
                session.execute(
                    update(EvaluationRow)
                    .where(
                        EvaluationRow.status == "running",
                        or_(
                            EvaluationRow.heartbeat_at.is_(None),
                            EvaluationRow.heartbeat_at < cutoff,
                        ),
                    )
                    .values(status="queued", claim=None)
                )
                session.commit()
                queued = session.scalars(
                    select(EvaluationRow.id).where(EvaluationRow.status == "queued")
                ).all()
        except Exception:
            log.exception("could not scan for evaluations to run")
            return
        for job_id in queued:
            self.submit(int(job_id))

    def _claim(self, job_id: int) -> str | None:
        """Take a queued job: the claim's token, or ``None`` if another process has it."""
        token = uuid.uuid4().hex
        with self.factory() as session:
            claimed = cast(
                CursorResult[Any],
                session.execute(
                    update(EvaluationRow)
                    .where(EvaluationRow.id == job_id, EvaluationRow.status == "queued")
                    .values(status="running", claim=token, heartbeat_at=utcnow())
                ),
            ).rowcount
            session.commit()
        return token if claimed else None

    def _mine(self, job_id: int, token: str, **values: Any) -> bool:
        """Update the job while this claim still holds it (a requeued and reclaimed job is
        another run's now)."""
        with self.factory() as session:
            done = cast(
                CursorResult[Any],
                session.execute(
                    update(EvaluationRow)
                    .where(
                        EvaluationRow.id == job_id,
                        EvaluationRow.claim == token,
                        EvaluationRow.status == "running",
                    )
                    .values(**values)
                ),
            ).rowcount
            session.commit()
        return bool(done)

    def run(self, job_id: int) -> None:
        """Claim and run one job (nothing if another process has it); a thread beats every
        ``BEAT_SECONDS`` while it runs, whatever phase it is in."""
        token = self._claim(job_id)
        if token is None:
            return
        with self.factory() as session:
            row = session.get(EvaluationRow, job_id)
            if row is None:
                return
            stored = dict(row.request)
            policy = session.get(PolicyRow, row.policy_id)
            name = policy.name if policy is not None else ""
        running = threading.Event()
        running.set()

        def beat() -> None:
            while running.is_set():
                time.sleep(BEAT_SECONDS)
                if not running.is_set():
                    return
                try:
                    if not self._mine(job_id, token, heartbeat_at=utcnow()):
                        return
                except Exception:
                    log.warning("evaluation %s: heartbeat failed", job_id, exc_info=True)

        beater = threading.Thread(target=beat, name=f"caldec-evaluation-{job_id}", daemon=True)
        beater.start()
        try:
            outcome = self._evaluate(name, stored)
        finally:
            running.clear()
        finished = utcnow()
        if "error" in outcome:
            self._mine(job_id, token, status="failed", error=outcome["error"], finished_at=finished)
        else:
            self._mine(job_id, token, status="done", result=outcome["result"], finished_at=finished)

    def _evaluate(self, name: str, stored: dict[str, Any]) -> dict[str, Any]:
        try:
            end = datetime.fromisoformat(stored.pop("to"))
            start = stored.pop("from", None)
            request = EvaluationRequest.model_validate(stored)
            shape = export.policy_shape(self.factory, name)
            logged = export.bandit_log(
                self.factory, shape, None if start is None else datetime.fromisoformat(start), end
            )
            return {"result": evaluate_log(logged, request)}
        except (ModelInputError, ServiceError) as exc:
            message = exc.message if isinstance(exc, ServiceError) else str(exc)
            return {"error": message[:1000]}
        except Exception as exc:
            log.exception("evaluation of %s failed", name)
            return {"error": f"internal error: {type(exc).__name__}"}
