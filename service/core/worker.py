"""The process-wide background worker: one daemon thread that runs the jobs each domain
registers (``service/bandits/jobs.py``, ``service/inventory/jobs.py``).

Single mode (one process): every pass runs every job as the learner.

Elected mode (``caldec serve --workers N``): each pass first settles this process's role: a
process that does not hold the learner lock (``service.core.coordination``) tries to take it, and a
learner that lost it steps down. Jobs hear of a change (``role_changed``) before they run, and
every pass runs them with ``learner`` saying whether this process holds the lock. A logged
reward therefore reaches every worker's decisions within two passes
(``CALDEC_SCHEDULER_INTERVAL_SECONDS`` each) plus the time to load a version.

A job that fails is logged and the others still run; the next pass tries again.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol

from caldec.service.core.coordination import Coordination

log = logging.getLogger("caldec.worker")


class Job(Protocol):
    """Background work of one domain."""

    name: str

    def run(self, learner: bool) -> None:
        """One pass; ``learner``: this process holds the learner lock (always, in single mode)."""

    def role_changed(self, learner: bool) -> None:
        """This process became the learner (``True``) or a follower (elected mode only)."""


class Worker:
    """Runs the registered jobs every ``interval`` seconds (never when ``interval`` is 0)."""

    def __init__(self, coordination: Coordination, *, interval: float) -> None:
        self.coordination = coordination
        self.interval = interval
        self.jobs: list[Job] = []
        self.is_learner = not coordination.elected
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="caldec-worker", daemon=True)

    @property
    def role(self) -> str:
        return "learner" if self.is_learner else "follower"

    def register(self, job: Job) -> None:
        self.jobs.append(job)

    def tick(self) -> None:
        """One pass: settle the role, then run every job."""
        self._settle_role()
        for job in self.jobs:
            try:
                job.run(self.is_learner)
            except Exception:
                log.exception("background job %s failed", job.name)

    def _settle_role(self) -> None:
        lock = self.coordination.learner
        if lock is None:
            return
        if self.is_learner and not lock.still_held():
            self._switch(False)
        if not self.is_learner and lock.try_acquire():
            self._switch(True)

    def _switch(self, learner: bool) -> None:
        self.is_learner = learner
        for job in self.jobs:
            job.role_changed(learner)
        log.info("this process is now the %s", self.role)

    def start(self) -> None:
        if self.interval > 0:
            self._thread.start()

    def stop(self) -> None:
        """Stop the thread (the learner lock stays held until ``release``)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def release(self) -> None:
        """Give up the learner lock (elected mode), after the last decision is logged."""
        if self.coordination.learner is not None:
            self.coordination.learner.release()

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.tick()
            except Exception:
                log.exception("background pass failed")
