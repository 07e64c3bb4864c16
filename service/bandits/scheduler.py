"""The server's background worker: periodic refits, snapshots, and syncing versions made by
other processes (``caldec refit``) or policies created by them."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from service.bandits import refit, repository
from service.bandits.runtime import PolicyRuntime, Registry, load_runtime, reload_into
from service.db import session_scope
from service.errors import RefitUnavailable

log = logging.getLogger("caldec.scheduler")


def refit_due(runtime: PolicyRuntime, now: float) -> bool:
    """After ``refit_every_n`` new calibration rewards, or ``refit_every_seconds`` with any."""
    if not runtime.recalibrates or runtime.params.get("refit_mode") == "inline":
        return False
    pending = runtime.pending_calibration
    if pending <= 0:
        return False
    if pending >= int(runtime.params["refit_every_n"]):
        return True
    return now - runtime.last_refit_at >= float(runtime.params["refit_every_seconds"])


def run_due_work(factory: sessionmaker[Session], registry: Registry, snapshot_every: int) -> None:
    """One pass: refit what is due, snapshot long replays. Failures are logged, not raised."""
    for runtime in registry.all():
        now = time.monotonic()
        if refit_due(runtime, now):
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
        if runtime.updates_since_version >= snapshot_every:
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
            with session_scope(factory) as session:
                registry.put(load_runtime(session, policies[policy_id]))
        elif runtime is not None and number > runtime.version:
            with session_scope(factory) as session:
                reload_into(session, runtime)
            log.info("picked up version %d of %s", runtime.version, runtime.name)


class Scheduler:
    """A daemon thread that runs ``run_due_work`` and ``sync_from_database`` periodically."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        registry: Registry,
        *,
        interval: float,
        sync_interval: float,
        snapshot_every: int,
        extra_work: Callable[[], None] | None = None,
    ) -> None:
        self.extra_work = extra_work
        self.factory = factory
        self.registry = registry
        self.interval = interval
        self.sync_interval = sync_interval
        self.snapshot_every = snapshot_every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="caldec-scheduler", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def _loop(self) -> None:
        last_sync = time.monotonic()
        while not self._stop.wait(self.interval):
            try:
                run_due_work(self.factory, self.registry, self.snapshot_every)
                if self.extra_work is not None:
                    self.extra_work()
                if time.monotonic() - last_sync >= self.sync_interval:
                    sync_from_database(self.factory, self.registry)
                    last_sync = time.monotonic()
            except Exception:
                log.exception("scheduler pass failed")
