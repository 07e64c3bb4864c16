"""The server's background worker.

Single mode (one process): settle closed reward windows, refit what is due, snapshot long
replays, and pick up versions made by other processes (``caldec refit``).

Elected mode (``caldec serve --workers N``): each pass, a process that does not hold the learner
lock tries to take it. The learner applies the rewards every worker logged (in log order,
exactly once), settles windows, refits, and publishes a version whenever its model changed; the
others load each newly published version. A logged reward therefore reaches every worker's
decisions within two passes (``CALDEC_SCHEDULER_INTERVAL_SECONDS`` each) plus the time to
load a version.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from service.bandits import refit, repository
from service.bandits.rewards import settle_due
from service.bandits.runtime import PolicyRuntime, Registry, reload_into
from service.coordination import Coordination
from service.db import session_scope
from service.errors import RefitUnavailable

log = logging.getLogger("caldec.scheduler")


def refit_due(runtime: PolicyRuntime, now: float, *, inline_allowed: bool = True) -> bool:
    """After ``refit_every_n`` new calibration rewards, or ``refit_every_seconds`` with any.

    ``refit_mode="inline"`` policies refit in the reward request instead, except under an
    elected learner (``inline_allowed=False``), where rewards are learned in the background.
    """
    if not runtime.recalibrates:
        return False
    if inline_allowed and runtime.params.get("refit_mode") == "inline":
        return False
    pending = runtime.pending_calibration
    if pending <= 0:
        return False
    if pending >= int(runtime.params["refit_every_n"]):
        return True
    return now - runtime.last_refit_at >= float(runtime.params["refit_every_seconds"])


def run_due_work(
    factory: sessionmaker[Session],
    registry: Registry,
    snapshot_every: int,
    coordination: Coordination,
) -> None:
    """One learner pass: settle windows, refit what is due, snapshot long replays. Failures
    are logged, not raised."""
    for runtime in registry.all():
        try:
            settle_due(factory, runtime, coordination, apply=True)
        except Exception:
            log.exception("settling the reward windows of %s failed", runtime.name)
        now = time.monotonic()
        if refit_due(runtime, now, inline_allowed=coordination.learns_inline):
            try:
                refit.refit(factory, runtime)
            except Exception as exc:
                if isinstance(exc, RefitUnavailable):
                    log.info("refit of %s skipped: %s", runtime.name, exc.message)
                else:
                    log.exception("refit of %s failed; serving model unchanged", runtime.name)
                with runtime.lock:  # wait for the next trigger before trying again
                    runtime.last_refit_at = now
                    runtime.refit_mark = runtime.n_calibration
        if coordination.learns_inline and runtime.updates_since_version >= snapshot_every:
            try:
                refit.snapshot(factory, runtime)
            except Exception:
                log.exception("snapshot of %s failed", runtime.name)


def sync_from_database(factory: sessionmaker[Session], registry: Registry) -> None:
    """Load policies created elsewhere and versions newer than the ones being served."""
    with session_scope(factory) as session:
        newest = repository.newest_version_numbers(session)
        policies = {p.id: p for p in repository.all_policies(session)}
    served = {r.policy_id: r for r in registry.all()}
    for policy_id, number in newest.items():
        runtime = served.get(policy_id)
        if runtime is None and policy_id in policies:
            registry.load_named(policies[policy_id].name)
        elif runtime is not None and number > runtime.version:
            with session_scope(factory) as session:
                reload_into(session, runtime, replay=registry.replay)
            log.debug("picked up version %d of %s", runtime.version, runtime.name)


class ElectedRole:
    """One process's part in elected mode: learner (holds the lock) or follower."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        registry: Registry,
        coordination: Coordination,
        *,
        snapshot_every: int,
        publish_keep: int = 20,
        on_learner: Callable[[], None] | None = None,
        on_follower: Callable[[], None] | None = None,
    ) -> None:
        if coordination.learner is None:
            raise ValueError("elected mode needs a learner lock")
        self.factory = factory
        self.registry = registry
        self.coordination = coordination
        self.snapshot_every = snapshot_every
        self.publish_keep = publish_keep
        self.on_learner = on_learner
        self.on_follower = on_follower
        self.is_learner = False
        registry.replay = False

    @property
    def name(self) -> str:
        return "learner" if self.is_learner else "follower"

    def _switch(self, learner: bool) -> None:
        """Become learner (replay the log onto the newest versions) or follower."""
        self.is_learner = learner
        self.registry.replay = learner
        with session_scope(self.factory) as session:
            for runtime in self.registry.all():
                reload_into(session, runtime, replay=learner)
        log.info("this process is now the %s", self.name)

    def tick(self) -> None:
        lock = self.coordination.learner
        assert lock is not None
        if self.is_learner and not lock.still_held():
            self._switch(False)
        if not self.is_learner and lock.try_acquire():
            self._switch(True)
        sync_from_database(self.factory, self.registry)
        if not self.is_learner:
            if self.on_follower is not None:
                self.on_follower()
            return
        for runtime in self.registry.all():
            with runtime.lock, session_scope(self.factory) as session:
                runtime.apply_logged(session)
        run_due_work(self.factory, self.registry, self.snapshot_every, self.coordination)
        for runtime in self.registry.all():
            if runtime.updates_since_version > 0:
                try:
                    refit.publish(self.factory, runtime, keep=self.publish_keep)
                except Exception:
                    log.exception("publishing a version of %s failed", runtime.name)
        if self.on_learner is not None:
            self.on_learner()

    def stop(self) -> None:
        lock = self.coordination.learner
        if lock is not None:
            lock.release()


class Scheduler:
    """A daemon thread that runs ``work`` every ``interval`` seconds; errors are logged."""

    def __init__(self, work: Callable[[], None], *, interval: float) -> None:
        self.work = work
        self.interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="caldec-scheduler", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.work()
            except Exception:
                log.exception("scheduler pass failed")


def single_pass(
    factory: sessionmaker[Session],
    registry: Registry,
    coordination: Coordination,
    *,
    snapshot_every: int,
    sync_interval: float,
    extra_work: Callable[[], None] | None = None,
) -> Callable[[], None]:
    """The single-mode scheduler's work: due work every pass, syncing every ``sync_interval``."""
    last_sync = [time.monotonic()]

    def work() -> None:
        run_due_work(factory, registry, snapshot_every, coordination)
        if extra_work is not None:
            extra_work()
        if time.monotonic() - last_sync[0] >= sync_interval:
            sync_from_database(factory, registry)
            last_sync[0] = time.monotonic()

    return work
