"""A bandit policy's model versions, the one home for them: reading (newest, latest refit, a
page, the newest number of each policy), building a model from one, and writing one (initial,
refit, snapshot, publish) with the pruning of old blobs.

A version is the regression state, the recalibrators (CalLinUCB) and the log position they
stand at; the serving model is always the newest version plus the rewards logged after its
position (``service/bandits/runtime.py``).

Blobs are stored only when the model state changes. A version whose model is the same as an
earlier one's (an archive, an unarchive, a retired arm, a rollback, a reset to the prior) is a
row with empty ``state``, no recalibrator and ``blob_version``, the number of the version (same
policy) that holds the blobs: always a version with blobs of its own, never another pointer.
Every reader goes through ``blobs_of`` (``model_from_version`` does), and pruning never drops
the blobs of a version that a kept version points at. All blobs of the database together stay
within a budget (``CALDEC_MAX_BLOB_BYTES``): a version that would take them past it is refused
(409 ``quota_exceeded``) and writes nothing.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any, Protocol

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer, sessionmaker

from caldec.models.bandits.linucb import LinUCB
from caldec.service.bandits.blobs import check_blob_budget, model_blobs, prunable_bytes, prune_blobs
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
from caldec.service.core.coordination import lock_policy
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict

log = logging.getLogger("caldec.versions")

_NO_BLOBS = (defer(ModelVersionRow.state), defer(ModelVersionRow.recalibrator))
DEFAULT_MAX_BLOB_BYTES = 2 * 1024**3  # CALDEC_MAX_BLOB_BYTES's default


class PolicyRuntime(Protocol):
    """What versioning reads of a served policy (``runtime.PolicyRuntime``; typed here so that
    this module, which the runtime imports, does not import it back)."""

    policy_id: int
    name: str
    version: int
    keep_versions: int
    model: LinUCB
    log_position: int
    n_calibration: int
    refit_mark: int
    lock: threading.RLock

    def adopt_version(self, number: int, *, updates_since_version: int | None = None) -> None:
        """Serve version ``number``."""


class StaleVersion(Conflict):
    """This process's model is older than the newest stored version."""


def latest_version(session: Session, policy_id: int) -> ModelVersionRow | None:
    return session.scalars(
        select(ModelVersionRow)
        .where(ModelVersionRow.policy_id == policy_id)
        .order_by(ModelVersionRow.version.desc())
        .limit(1)
    ).first()


def latest_refit(session: Session, policy_id: int) -> ModelVersionRow | None:
    return session.scalars(
        select(ModelVersionRow)
        .where(ModelVersionRow.policy_id == policy_id, ModelVersionRow.reason == "refit")
        .options(*_NO_BLOBS)
        .order_by(ModelVersionRow.version.desc())
        .limit(1)
    ).first()


def page(
    session: Session,
    policy_id: int,
    after: int = 0,
    limit: int | None = None,
    newest_first: bool = False,
) -> Sequence[ModelVersionRow]:
    """A policy's versions above ``after`` in order, without their blobs (cursor paging); with
    ``newest_first``, those below ``after`` (any, when it is 0) from the newest down."""
    where = [ModelVersionRow.policy_id == policy_id]
    if not newest_first:
        where.append(ModelVersionRow.version > after)
    elif after > 0:
        where.append(ModelVersionRow.version < after)
    column = ModelVersionRow.version
    query = (
        select(ModelVersionRow)
        .where(*where)
        .options(*_NO_BLOBS)
        .order_by(column.desc() if newest_first else column)
    )
    return session.scalars(query if limit is None else query.limit(limit)).all()


RESTARTS = ("rollback", "reset")  # versions whose model did not learn the log before them


def learning_floor(session: Session, policy_id: int) -> int:
    """The log position of the policy's newest rollback or reset (0 if none): the served model
    learned no reward at or before it that came after its target, so refits start after it."""
    floor = session.scalar(
        select(func.max(ModelVersionRow.log_position)).where(
            ModelVersionRow.policy_id == policy_id, ModelVersionRow.reason.in_(RESTARTS)
        )
    )
    return int(floor or 0)


def newest_version_numbers(session: Session) -> dict[int, int]:
    rows = session.execute(
        select(ModelVersionRow.policy_id, func.max(ModelVersionRow.version)).group_by(
            ModelVersionRow.policy_id
        )
    ).all()
    return {int(pid): int(v) for pid, v in rows}


def refit_metrics(session: Session) -> list[tuple[str, int, dict[str, Any]]]:
    """``(policy, version, metrics)`` of each policy's newest refit version, for the
    calibration gauges (one row per policy, however many refits)."""
    newest = (
        select(ModelVersionRow.policy_id, func.max(ModelVersionRow.version).label("version"))
        .where(ModelVersionRow.reason == "refit")
        .group_by(ModelVersionRow.policy_id)
        .subquery()
    )
    rows = session.execute(
        select(PolicyRow.name, ModelVersionRow.version, ModelVersionRow.metrics)
        .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
        .join(
            newest,
            (newest.c.policy_id == ModelVersionRow.policy_id)
            & (newest.c.version == ModelVersionRow.version),
        )
        .order_by(PolicyRow.name)
    ).all()
    return [(str(n), int(v), dict(m or {})) for n, v, m in rows]


def newest_version_by_name(session: Session) -> list[tuple[str, int]]:
    """``(policy, newest version number)`` of every policy."""
    rows = session.execute(
        select(PolicyRow.name, func.max(ModelVersionRow.version))
        .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
        .group_by(PolicyRow.name)
    ).all()
    return [(str(n), int(v)) for n, v in rows]


def initial_version(policy: PolicyRow) -> ModelVersionRow:
    model = policy.config.new_model(len(policy.arms), policy.n_features)
    state, recal = model_blobs(model)
    return ModelVersionRow(
        policy_id=policy.id,
        version=1,
        reason="initial",
        state=state,
        recalibrator=recal,
        log_position=0,
        n_calibration=0,
        refit_mark=0,
        metrics={},
    )


def add_version(
    session: Session,
    runtime: PolicyRuntime,
    reason: str,
    state: bytes,
    recalibrator: bytes | None,
    position: int,
    n_calibration: int,
    refit_mark: int,
    metrics: dict[str, Any],
    *,
    budget: int = DEFAULT_MAX_BLOB_BYTES,
) -> int:
    """Commit the policy's next model version with its own blobs; returns its number. Call
    with the lock held.

    Refused (``StaleVersion``, a 409) when the newest stored version is not the one this
    process serves: a version built on an out-of-date model (another process added an arm or
    imported a log meanwhile) must never become the newest. Refused (``QuotaExceeded``, a
    409) when its blobs would take the database's past ``budget`` bytes (counting what the
    pruning after it frees). Either refusal rolls back the session: nothing is written."""
    number = _next_number(session, runtime)
    new = len(state) + len(recalibrator or b"")
    freed = prunable_bytes(session, runtime.policy_id, number, runtime.keep_versions)
    check_blob_budget(
        session, new, budget, freed=freed, what=f"version {number} of {runtime.name!r}"
    )
    return _commit(
        session, runtime, number,
        ModelVersionRow(
            policy_id=runtime.policy_id, version=number, reason=reason, state=state,
            recalibrator=recalibrator, log_position=position, n_calibration=n_calibration,
            refit_mark=refit_mark, metrics=metrics,
        ),
    )  # fmt: skip


def add_shared_version(
    session: Session,
    runtime: PolicyRuntime,
    reason: str,
    shares: int,
    position: int,
    n_calibration: int,
    refit_mark: int,
    metrics: dict[str, Any],
) -> int:
    """Commit the policy's next model version serving the blobs of its version ``shares``
    (or of the one that points at): no blob is written, so no budget applies. Refused like
    ``add_version`` when this process's model is stale, or (``Conflict``) when those blobs
    were pruned. Call with the lock held."""
    number = _next_number(session, runtime)
    holder = _holder_with_blobs(session, runtime.policy_id, shares)
    if holder is None:
        session.rollback()
        raise Conflict(f"version {shares} of {runtime.name!r} no longer holds its model")
    return _commit(
        session, runtime, number,
        ModelVersionRow(
            policy_id=runtime.policy_id, version=number, reason=reason, state=b"",
            recalibrator=None, log_position=position, n_calibration=n_calibration,
            refit_mark=refit_mark, metrics=metrics, blob_version=holder,
        ),
    )  # fmt: skip


def add_unchanged_version(
    session: Session, runtime: PolicyRuntime, reason: str, metrics: dict[str, Any]
) -> int:
    """Commit the policy's next version with the model of the newest one (the one this
    process serves): its blobs, log position and counters, so that it loads, now or after a
    restart, as the newest did (plus the rewards logged after that position, as always). For
    a change of the policy that leaves the model as it is (an archive, a retired arm)."""
    newest = version_row(session, runtime.policy_id, runtime.version)
    if newest is None:
        session.rollback()
        raise StaleVersion(f"policy {runtime.name!r} has no version {runtime.version} stored")
    return add_shared_version(
        session, runtime, reason, newest.version, newest.log_position, newest.n_calibration,
        newest.refit_mark, metrics,
    )  # fmt: skip


def version_row(session: Session, policy_id: int, number: int) -> ModelVersionRow | None:
    """One version of the policy, without its blobs (they load if read)."""
    return session.scalars(
        select(ModelVersionRow)
        .where(ModelVersionRow.policy_id == policy_id, ModelVersionRow.version == number)
        .options(*_NO_BLOBS)
    ).first()


def _holder_with_blobs(session: Session, policy_id: int, number: int) -> int | None:
    """The number of the version holding version ``number``'s blobs, or ``None`` when there
    is no such version or its blobs were pruned (read without transferring any blob)."""
    pointer = session.execute(
        select(ModelVersionRow.blob_version).where(
            ModelVersionRow.policy_id == policy_id, ModelVersionRow.version == number
        )
    ).first()
    if pointer is None:
        return None
    holder = number if pointer[0] is None else int(pointer[0])
    size = session.scalar(
        select(func.length(ModelVersionRow.state)).where(
            ModelVersionRow.policy_id == policy_id, ModelVersionRow.version == holder
        )
    )
    return holder if size else None


def _next_number(session: Session, runtime: PolicyRuntime) -> int:
    """The next version's number, under the policy's lock (``StaleVersion`` if this process
    does not serve the newest)."""
    lock_policy(session, runtime.policy_id)
    newest = latest_number(session, runtime.policy_id)
    if newest is not None and newest != runtime.version:
        session.rollback()
        raise StaleVersion(
            f"policy {runtime.name!r} has version {newest} stored and this process "
            f"serves {runtime.version}; it reloads, try again"
        )
    return (newest or 0) + 1


def latest_number(session: Session, policy_id: int) -> int | None:
    """The newest version's number (without reading any blob)."""
    number = session.scalar(
        select(func.max(ModelVersionRow.version)).where(ModelVersionRow.policy_id == policy_id)
    )
    return None if number is None else int(number)


def _commit(session: Session, runtime: PolicyRuntime, number: int, row: ModelVersionRow) -> int:
    session.add(row)
    try:
        session.commit()
    except IntegrityError as exc:
        session.rollback()
        raise Conflict("another process stored a version of this policy at the same time") from exc
    try:  # best effort: the version is stored whatever happens to the old blobs
        prune_blobs(session, runtime.policy_id, number, runtime.keep_versions)
    except Exception:
        session.rollback()
        log.warning("pruning old version blobs of %s failed", runtime.name, exc_info=True)
    return number


def snapshot(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    *,
    budget: int = DEFAULT_MAX_BLOB_BYTES,
) -> int | None:
    """Store the serving model as a new version so start-up replays fewer rewards (``None``
    when another process stored a newer version first: the next sync reloads from it)."""
    try:
        return _store_serving(factory, runtime, "snapshot", only_if_newest=False, budget=budget)
    except StaleVersion:
        return None


def publish(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    keep: int = 20,
    *,
    budget: int = DEFAULT_MAX_BLOB_BYTES,
) -> int | None:
    """The elected learner's new version for the other workers to load; ``None`` when another
    process stored a newer version first (the learner then reloads from it). The blobs of all
    but the newest ``keep`` published versions are dropped (except those a kept version points
    at): their rows (number, log position) stay, and the log replays them from an older full
    version."""
    number = _store_serving(factory, runtime, "publish", only_if_newest=True, budget=budget)
    if number is not None and keep > 0:
        with session_scope(factory) as session:
            prune_blobs(session, runtime.policy_id, number, keep, reason="publish")
    return number


def _store_serving(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    reason: str,
    *,
    only_if_newest: bool,
    budget: int,
) -> int | None:
    with runtime.lock, session_scope(factory) as session:
        if only_if_newest:
            lock_policy(session, runtime.policy_id)
            newest = latest_number(session, runtime.policy_id)
            if newest is not None and newest != runtime.version:
                return None
        state, recal = model_blobs(runtime.model)
        number = add_version(
            session,
            runtime,
            reason,
            state,
            recal,
            runtime.log_position,
            runtime.n_calibration,
            runtime.refit_mark,
            {},
            budget=budget,
        )
        runtime.adopt_version(number, updates_since_version=0)
        return number
