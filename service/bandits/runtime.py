"""The in-memory serving state of each policy, and how it is rebuilt from the database.

A policy's serving model is always ``latest stored version + the rewards logged after that
version's log position``, replayed in log order. That is how the server starts, how it picks up
a version made by another process (``caldec refit``), and what the durability test checks.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.bandits.features import FeatureSchema
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.policy import PolicyConfig, RewardRules
from caldec.models.bandits.serving import ServedPolicy
from caldec.models.errors import ModelInputError
from caldec.service.bandits import blobs, repository, versions
from caldec.service.bandits.metrics import QUARANTINED
from caldec.service.bandits.tables import PolicyRow
from caldec.service.core.errors import PolicyUnavailable

log = logging.getLogger("caldec.runtime")


@dataclass(kw_only=True)
class PolicyRuntime(ServedPolicy):
    """A served policy: the model and serving counters (``ServedPolicy``, shared with the
    in-process runner) plus what the server keeps. ``lock`` guards the model and every
    counter."""

    policy_id: int
    name: str
    algorithm: str
    arms: list[str]
    n_features: int
    config: PolicyConfig  # its parameters; ``serving`` and ``rules`` are built from them
    version: int = 1
    last_refit_at: float = field(default_factory=time.monotonic)
    lock: threading.RLock = field(default_factory=threading.RLock)
    keep_versions: int = 20  # versions whose blobs are kept (CALDEC_KEEP_VERSIONS)
    # refits of this policy, one at a time (a request arriving meanwhile joins the running one)
    refit_lock: threading.Lock = field(default_factory=threading.Lock)
    refit_generation: int = 0
    last_refit: Any = None
    last_refit_data: tuple[int, int] = (-1, -1)  # (log position, version) after the last refit

    def adopt_version(
        self,
        number: int,
        *,
        model: LinUCB | None = None,
        arms: list[str] | None = None,
        config: PolicyConfig | None = None,
        log_position: int | None = None,
        n_calibration: int | None = None,
        refit_mark: int | None = None,
        updates_since_version: int | None = None,
        refitted: bool = False,
    ) -> None:
        """Serve version ``number``: the one way every caller (a refit, a snapshot, a rollback
        or reset, an arm change, an archive, a reload) moves the runtime to a new version.
        What is not given stays; ``refitted`` starts the refit clock again. Call with ``lock``
        held."""
        self.version = number
        given = {
            "model": model, "arms": arms, "config": config, "log_position": log_position,
            "n_calibration": n_calibration, "refit_mark": refit_mark,
            "updates_since_version": updates_since_version,
        }  # fmt: skip
        for name, value in given.items():
            if value is not None:
                setattr(self, name, value)
        if refitted:
            self.last_refit_at = time.monotonic()

    @property
    def arm_index(self) -> dict[str, int]:
        return {arm: i for i, arm in enumerate(self.arms)}

    @property
    def retired(self) -> frozenset[str]:
        """Arms retired from the live policy: kept in its history, never chosen again."""
        return frozenset(self.config.retired_arms or ())

    @cached_property
    def features(self) -> FeatureSchema | None:
        """The declared named features (``None``: contexts are vectors only)."""
        specs = self.config.features
        return FeatureSchema.of(specs) if specs else None

    @cached_property
    def rules(self) -> RewardRules:
        """Built once: the reward rules never change after a policy is created (hot path)."""
        return self.config.reward_rules()

    def context_matrix(self, context: Any) -> np.ndarray[Any, np.dtype[np.float64]]:
        """A stored decision context as the ``(d,)`` or ``(K, d)`` array the model scores."""
        if isinstance(context, dict):  # an ineligible arm's context may be missing: zeros
            zeros = [0.0] * self.n_features
            return np.array([context.get(arm, zeros) for arm in self.arms], dtype=np.float64)
        return np.asarray(context, dtype=np.float64)

    def apply_reward(
        self,
        reward_id: int,
        arm_index: int,
        context: Any,
        reward: float,
        is_calibration: bool,
        source: str = "webhook",
    ) -> None:
        """Apply one logged reward (in log order). Call with ``lock`` held."""
        row = None
        if self.trains_on(is_calibration):  # a legacy withheld row is never read
            x = self.context_matrix(context)
            row = x[arm_index] if x.ndim == 2 else x
        self.learn(
            arm_index,
            row,
            reward,
            is_calibration=is_calibration,
            source=source,
            position=reward_id,
        )

    def apply_logged(self, session: Session) -> int:
        """Apply the rewards logged after ``log_position``, in log order; how many. Call with
        ``lock`` held (start-up, the elected learner's tail, and settling in single mode).

        A row the model cannot learn (``ModelInputError``: it would make the state non-finite)
        is quarantined, not fatal: flagged in the database, counted, logged, and skipped, and
        the policy goes on serving (the model is unchanged by the failed update).
        """
        rows = repository.rewards_after(session, self.policy_id, self.log_position)
        bad = 0
        for row in rows:
            try:
                self.apply_reward(
                    row.id, row.arm_index, row.context, row.reward, row.is_calibration, row.source
                )
            except ModelInputError as exc:
                bad += 1
                self.log_position = max(self.log_position, row.id)
                repository.quarantine_reward(session, row.id, str(exc))
                QUARANTINED.labels(self.name).inc()
                log.error(
                    "policy %s: logged reward %d quarantined (not learned): %s",
                    self.name, row.id, exc,
                )  # fmt: skip
        if bad:
            session.commit()
        return len(rows) - bad

    def checkpoint(self, arms: list[int]) -> tuple[Any, ...]:
        """The state that learning rewards of ``arms`` changes, for ``restore``."""
        return (
            self.model.checkpoint(arms),
            self.log_position,
            self.n_calibration,
            self.updates_since_version,
        )

    def restore(self, saved: tuple[Any, ...]) -> None:
        model, self.log_position, self.n_calibration, self.updates_since_version = saved
        self.model.restore(model)


def load_runtime(session: Session, policy: PolicyRow, *, replay: bool = True) -> PolicyRuntime:
    """Rebuild a policy from its latest version plus (``replay``) the rewards logged after it."""
    version = versions.latest_version(session, policy.id)
    if version is None:
        raise LookupError(f"policy {policy.name!r} has no stored model version")
    config = policy.config
    runtime = PolicyRuntime(
        serving=config.serving_rules(),
        policy_id=policy.id,
        name=policy.name,
        algorithm=policy.algorithm,
        arms=list(policy.arms),
        n_features=policy.n_features,
        config=config,
        model=blobs.model_from_version(policy, version),
        version=version.version,
        log_position=version.log_position,
        n_calibration=version.n_calibration,
        refit_mark=version.refit_mark,
    )
    if replay:
        runtime.apply_logged(session)
    return runtime


def reload_into(session: Session, runtime: PolicyRuntime, *, replay: bool = True) -> None:
    """Rebuild ``runtime`` in place from the database, holding its lock throughout.

    Rewards are written under the same lock, so none can slip between the read and the swap.
    ``replay=False`` (an elected follower) serves the stored version exactly.
    """
    with runtime.lock:
        policy = session.get(PolicyRow, runtime.policy_id)
        if policy is None:
            return
        fresh = load_runtime(session, policy, replay=replay)
        runtime.adopt_version(
            fresh.version,
            model=fresh.model,
            arms=fresh.arms,  # an arm added or retired elsewhere comes with a version
            config=fresh.config,
            log_position=fresh.log_position,
            n_calibration=fresh.n_calibration,
            refit_mark=fresh.refit_mark,
            updates_since_version=fresh.updates_since_version,
        )


class Registry:
    """The policies this process serves, by name.

    With a session ``factory``, a policy created by another process is loaded on first use;
    ``replay`` says whether loading replays the rewards logged after the stored version (the
    learner) or serves that version exactly (an elected follower).
    """

    def __init__(
        self,
        factory: sessionmaker[Session] | None = None,
        *,
        replay: bool = True,
        keep_versions: int = 20,
    ) -> None:
        self._by_name: dict[str, PolicyRuntime] = {}
        # policies whose stored state could not be loaded, with the error's type (the log has
        # the whole error); a database error is never one of these (it is retried)
        self.unavailable: dict[str, str] = {}
        self._lock = threading.Lock()
        self.factory = factory
        self.replay = replay
        self.keep_versions = keep_versions

    def get(self, name: str) -> PolicyRuntime | None:
        return self._by_name.get(name)

    def load_named(self, name: str) -> PolicyRuntime | None:
        """Load a policy this process does not serve yet (``None`` if there is none)."""
        if self.factory is None:
            return None
        with self.factory() as session:
            policy = repository.policy_by_name(session, name)
            if policy is None:
                return None
            return self._adopt(session, policy)

    def by_id(self, session: Session, policy_id: int) -> PolicyRuntime | None:
        for runtime in self.all():
            if runtime.policy_id == policy_id:
                return runtime
        policy = session.get(PolicyRow, policy_id)
        return None if policy is None or self.factory is None else self._adopt(session, policy)

    def _adopt(self, session: Session, policy: PolicyRow) -> PolicyRuntime:
        with self._lock:
            known = self._by_name.get(policy.name)
            if known is not None:
                return known
            if policy.name in self.unavailable:
                raise PolicyUnavailable(f"policy {policy.name!r} could not be loaded")
            try:
                runtime = load_runtime(session, policy, replay=self.replay)
            except DBAPIError:
                raise
            except Exception as exc:
                self.unavailable[policy.name] = type(exc).__name__
                log.exception("policy %s could not be loaded", policy.name)
                raise PolicyUnavailable(f"policy {policy.name!r} could not be loaded") from exc
            runtime.keep_versions = self.keep_versions
            self._by_name[runtime.name] = runtime
            return runtime

    def put(self, runtime: PolicyRuntime) -> None:
        runtime.keep_versions = self.keep_versions
        with self._lock:
            self._by_name[runtime.name] = runtime
            self.unavailable.pop(runtime.name, None)

    def all(self) -> list[PolicyRuntime]:
        with self._lock:
            return list(self._by_name.values())

    def load_all(self, session: Session) -> None:
        """Load every policy; one that cannot be loaded (a stored state it cannot read) is
        logged and left out (``unavailable``: its requests get 503), and the rest serve."""
        for policy in repository.all_policies(session):
            try:
                self.put(load_runtime(session, policy, replay=self.replay))
            except DBAPIError:  # the database, not the policy: fail as before (503 or exit)
                raise
            except Exception as exc:  # one broken policy must not stop the others
                session.rollback()
                self.unavailable[policy.name] = type(exc).__name__
                log.exception("policy %s could not be loaded; the others serve", policy.name)
