"""The runner of offline evaluations (``service/bandits/evaluation_jobs.py`` holds the jobs):
each server process claims queued jobs one at a time, fairly across policies, beats while one
runs, fails it past ``CALDEC_EVALUATION_TIMEOUT_SECONDS`` and stops it when it is cancelled."""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import CursorResult, func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.errors import ModelInputError
from caldec.service.bandits import export
from caldec.service.bandits.evaluation import EvaluationRequest, evaluate_log
from caldec.service.bandits.tables import EvaluationRow, PolicyRow
from caldec.service.core.db import utcnow
from caldec.service.core.errors import ServiceError

log = logging.getLogger("caldec.bandits.evaluations")

STALE_SECONDS = 120.0
BEAT_SECONDS = 5.0
SCAN_SECONDS = 30.0
TIMEOUT_SECONDS = 3600.0  # CALDEC_EVALUATION_TIMEOUT_SECONDS's default


class _Stopped(Exception):
    """Raised by a run's check: the job was cancelled or lost, timed out, or the runner stops."""


class _Run:
    """One claimed job while it runs: its deadline, and why it must stop (``None``: it goes
    on). ``halt`` is set by the beat (a cancel or a lost claim seen in the database, the time
    limit) or the runner (stopping); ``check`` raises at the compute thread's next check."""

    def __init__(self, job_id: int, token: str, timeout: float, stopping: threading.Event):
        self.job_id = job_id
        self.token = token
        self.timeout = timeout
        self.deadline = time.monotonic() + timeout
        self.reason: str | None = None  # cancelled | timeout | stopping
        self.finished = threading.Event()
        self._stopping = stopping

    def halt(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason

    def check(self) -> None:
        if self.reason is None and time.monotonic() >= self.deadline:
            self.halt("timeout")
        if self.reason is None and self._stopping.is_set():
            self.halt("stopping")
        if self.reason is not None:
            raise _Stopped(self.reason)


class EvaluationRunner:
    """One thread per process that runs claimed jobs one at a time, taking them fairly across
    policies, each within ``timeout_seconds``."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        *,
        timeout_seconds: float = TIMEOUT_SECONDS,
        beat_seconds: float = BEAT_SECONDS,
    ) -> None:
        self.factory = factory
        self.timeout_seconds = timeout_seconds
        self.beat_seconds = beat_seconds
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._served: dict[int, float] = {}  # policy id -> when this process last took its job
        self._last_scan = float("-inf")  # scan at start
        self._thread = threading.Thread(target=self._loop, name="caldec-evaluations", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread; a job running now stops at its next check and is queued again
        (the next process to start runs it)."""
        self._stopping.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def submit(self, job_id: int) -> None:
        """A job was queued: look for work now (the fair choice picks which job runs next)."""
        self._wake.set()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            self._wake.clear()
            if time.monotonic() - self._last_scan >= SCAN_SECONDS:
                self._requeue_stale()
            try:
                while not self._stopping.is_set() and self.run_next():
                    if time.monotonic() - self._last_scan >= SCAN_SECONDS:
                        self._requeue_stale()
            except Exception:  # a job's failure is stored by run; this is the database's
                log.exception("evaluations could not be run")
            self._wake.wait(SCAN_SECONDS)

    def _requeue_stale(self) -> None:
        """Queue again the jobs whose process stopped beating."""
        self._last_scan = time.monotonic()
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
        except Exception:
            log.exception("could not scan for evaluations to run")

    def next_job(self) -> int | None:
        """The job to run next: the oldest queued one of the policy with the fewest jobs
        running (in every process), then of the policy this process served longest ago."""
        with self.factory() as session:
            oldest = session.execute(
                select(EvaluationRow.policy_id, func.min(EvaluationRow.id))
                .where(EvaluationRow.status == "queued")
                .group_by(EvaluationRow.policy_id)
            ).all()
            if not oldest:
                return None
            running = dict(
                session.execute(
                    select(EvaluationRow.policy_id, func.count())
                    .where(EvaluationRow.status == "running")
                    .group_by(EvaluationRow.policy_id)
                ).all()
            )
        policy_id, job_id = min(
            ((int(p), int(j)) for p, j in oldest),
            key=lambda pj: (int(running.get(pj[0], 0)), self._served.get(pj[0], -1.0), pj[1]),
        )
        return job_id

    def run_next(self) -> bool:
        """Claim and run the next job (``next_job``); ``False`` when none is queued."""
        for _ in range(10):  # another process claimed it first: choose again
            job_id = self.next_job()
            if job_id is None:
                return False
            if self.run(job_id):
                return True
        return True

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
        """Update the job while this claim still holds it (a cancelled job, or a requeued and
        reclaimed one, is not this run's any more)."""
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

    def run(self, job_id: int) -> bool:
        """Claim and run one job (``False``, and nothing done, if another process has it); a
        thread beats every ``beat_seconds`` while it runs, whatever phase it is in, and
        watches for a cancel and the time limit."""
        token = self._claim(job_id)
        if token is None:
            return False
        with self.factory() as session:
            row = session.get(EvaluationRow, job_id)
            if row is None:
                return True
            stored = dict(row.request)
            self._served[row.policy_id] = time.monotonic()
            policy = session.get(PolicyRow, row.policy_id)
            name = policy.name if policy is not None else ""
        run = _Run(job_id, token, self.timeout_seconds, self._stopping)
        beater = threading.Thread(
            target=self._beat, args=(run,), name=f"caldec-evaluation-{job_id}", daemon=True
        )
        beater.start()
        try:
            outcome = self._evaluate(name, stored, run.check)
        finally:
            run.finished.set()
        if run.reason is None and time.monotonic() >= run.deadline:
            run.halt("timeout")  # it finished, but too late: its result is discarded
        self._finish(run, outcome)
        return True

    def _beat(self, run: _Run) -> None:
        while True:
            left = run.deadline - time.monotonic()
            if run.finished.wait(max(0.0, min(self.beat_seconds, left))):
                return
            if time.monotonic() >= run.deadline:  # stuck in a phase without checks
                run.halt("timeout")
                self._finish(run, {})
                return
            try:
                if not self._mine(run.job_id, run.token, heartbeat_at=utcnow()):
                    run.halt("cancelled")  # or requeued and claimed by another process
                    return
            except Exception:
                log.warning("evaluation %s: heartbeat failed", run.job_id, exc_info=True)

    def _finish(self, run: _Run, outcome: dict[str, Any]) -> None:
        """Store the outcome while the claim holds (a cancelled job's result is discarded)."""
        finished = utcnow()
        if run.reason == "timeout":
            error = f"timed out after {run.timeout:g} s (CALDEC_EVALUATION_TIMEOUT_SECONDS)"
            self._mine(run.job_id, run.token, status="failed", error=error, finished_at=finished)
        elif run.reason == "stopping":  # the server stops: the next one runs it again
            self._mine(run.job_id, run.token, status="queued", claim=None, heartbeat_at=None)
        elif run.reason is not None:
            return
        elif "error" in outcome:
            self._mine(
                run.job_id, run.token, status="failed", error=outcome["error"], finished_at=finished
            )
        else:
            self._mine(
                run.job_id, run.token, status="done", result=outcome["result"], finished_at=finished
            )

    def _evaluate(
        self, name: str, stored: dict[str, Any], check: Callable[[], None]
    ) -> dict[str, Any]:
        try:
            end = datetime.fromisoformat(stored.pop("to"))
            start = stored.pop("from", None)
            request = EvaluationRequest.model_validate(stored)
            shape = export.policy_shape(self.factory, name)
            logged = export.bandit_log(
                self.factory, shape, None if start is None else datetime.fromisoformat(start), end
            )
            check()
            return {"result": evaluate_log(logged, request, check=check)}
        except _Stopped:
            return {}
        except (ModelInputError, ServiceError) as exc:
            message = exc.message if isinstance(exc, ServiceError) else str(exc)
            return {"error": message[:1000]}
        except Exception as exc:
            log.exception("evaluation of %s failed", name)
            return {"error": f"internal error: {type(exc).__name__}"}
