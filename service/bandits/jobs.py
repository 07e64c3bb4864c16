"""The bandit domain's background job (``service/core/worker.py`` runs it).

Single mode: settle closed reward windows, refit what is due, snapshot long replays, and pick
up versions made by other processes (``caldec refit``) every ``CALDEC_SYNC_INTERVAL_SECONDS``.

Elected mode: the learner applies the rewards every worker logged (in log order, exactly once),
settles windows, refits, and publishes a version whenever its model changed; the others load
each newly published version.
"""

from __future__ import annotations

import logging
import time
from dataclasses import KW_ONLY, dataclass, field

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits import refit, repository, versions
from caldec.service.bandits.runtime import PolicyRuntime, Registry, reload_into
from caldec.service.bandits.settling import settle_due
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import session_scope
from caldec.service.core.errors import QuotaExceeded, RefitUnavailable

log = logging.getLogger("caldec.bandits.jobs")


def refit_due(runtime: PolicyRuntime, now: float, *, inline_allowed: bool = True) -> bool:
    """The background trigger (``ServedPolicy.background_refit_due``). ``refit_mode="inline"``
    policies refit in the reward request instead, except under an elected learner
    (``inline_allowed=False``), where rewards are learned in the background."""
    if inline_allowed and runtime.serving.refit_mode == "inline":
        return False
    return runtime.background_refit_due(now - runtime.last_refit_at)


def run_due_work(
    factory: sessionmaker[Session],
    registry: Registry,
    snapshot_every: int,
    coordination: Coordination,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> None:
    """One learner pass: settle windows, refit what is due, snapshot long replays (within the
    blob ``budget``). Failures are logged, not raised."""
    for runtime in registry.all():
        try:
            settle_due(factory, runtime, coordination, apply=True)
        except Exception:
            log.exception("settling the reward windows of %s failed", runtime.name)
        now = time.monotonic()
        if refit_due(runtime, now, inline_allowed=coordination.learns_inline):
            try:
                refit.run_refit(factory, runtime, budget)
            except Exception as exc:
                if isinstance(exc, RefitUnavailable):
                    log.info("refit of %s skipped: %s", runtime.name, exc.message)
                elif isinstance(exc, QuotaExceeded):
                    log.warning("refit of %s not stored: %s", runtime.name, exc.message)
                else:
                    log.exception("refit of %s failed; serving model unchanged", runtime.name)
                with runtime.lock:  # wait for the next trigger before trying again
                    runtime.last_refit_at = now
                    runtime.refit_mark = runtime.n_calibration
        if coordination.learns_inline and runtime.updates_since_version >= snapshot_every:
            try:
                versions.snapshot(factory, runtime, budget=budget)
            except QuotaExceeded as exc:  # the log still holds every reward: replayed instead
                log.warning("snapshot of %s skipped: %s", runtime.name, exc.message)
            except Exception:
                log.exception("snapshot of %s failed", runtime.name)


def sync_from_database(factory: sessionmaker[Session], registry: Registry) -> None:
    """Load policies created elsewhere and versions newer than the ones being served."""
    with session_scope(factory) as session:
        newest = versions.newest_version_numbers(session)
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


@dataclass(eq=False)  # a job is itself, not its settings
class BanditJob:
    """The bandit policies' share of each background pass."""

    name = "bandits"  # not a field: unannotated

    factory: sessionmaker[Session]
    registry: Registry
    coordination: Coordination
    _: KW_ONLY
    snapshot_every: int
    sync_interval: float
    publish_keep: int = 20
    max_blob_bytes: int = versions.DEFAULT_MAX_BLOB_BYTES
    _last_sync: float = field(init=False, default_factory=lambda: time.monotonic())

    def __post_init__(self) -> None:
        if self.coordination.elected:
            self.registry.replay = False  # a follower until elected

    def role_changed(self, learner: bool) -> None:
        """Become learner (replay the log onto the newest versions) or follower (serve them)."""
        self.registry.replay = learner
        with session_scope(self.factory) as session:
            for runtime in self.registry.all():
                reload_into(session, runtime, replay=learner)

    def run(self, learner: bool) -> None:
        if not self.coordination.elected:
            run_due_work(
                self.factory, self.registry, self.snapshot_every, self.coordination,
                self.max_blob_bytes,
            )  # fmt: skip
            if time.monotonic() - self._last_sync >= self.sync_interval:
                sync_from_database(self.factory, self.registry)
                self._last_sync = time.monotonic()
            return
        sync_from_database(self.factory, self.registry)
        if not learner:
            return
        for runtime in self.registry.all():
            with runtime.lock, session_scope(self.factory) as session:
                runtime.apply_logged(session)
        run_due_work(
            self.factory, self.registry, self.snapshot_every, self.coordination,
            self.max_blob_bytes,
        )  # fmt: skip
        for runtime in self.registry.all():
            if runtime.updates_since_version > 0:
                try:
                    versions.publish(
                        self.factory, runtime, keep=self.publish_keep, budget=self.max_blob_bytes
                    )
                except QuotaExceeded as exc:  # the followers replay nothing: they wait for it
                    log.warning("publishing a version of %s skipped: %s", runtime.name, exc.message)
                except Exception:
                    log.exception("publishing a version of %s failed", runtime.name)
