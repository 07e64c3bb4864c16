"""A bandit policy's model versions, the one home for them: reading (newest, latest refit, a
page, the newest number of each policy), building a model from one, and writing one (initial,
refit, snapshot, publish) with the pruning of old blobs.

A version is the regression state, the recalibrators (CalLinUCB) and the log position they
stand at; the serving model is always the newest version plus the rewards logged after its
position (``service/bandits/runtime.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer, sessionmaker

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.factory import new_model
from caldec.models.bandits.linucb import LinUCB
from caldec.models.persistence import decode_state, encode_state
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
from caldec.service.coordination import lock_policy
from caldec.service.db import session_scope
from caldec.service.errors import Conflict

if TYPE_CHECKING:
    from caldec.service.bandits.runtime import PolicyRuntime

log = logging.getLogger("caldec.versions")

_NO_BLOBS = (defer(ModelVersionRow.state), defer(ModelVersionRow.recalibrator))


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


def model_blobs(model: LinUCB) -> tuple[bytes, bytes | None]:
    """The regression state and (for CalLinUCB) the recalibrators, as npz blobs."""
    recal = encode_state(model.recalibrator_state()) if isinstance(model, CalLinUCB) else None
    return encode_state(model.regression_state()), recal


def model_from_version(policy: PolicyRow, version: ModelVersionRow) -> LinUCB:
    model = new_model(policy.algorithm, len(policy.arms), policy.n_features, policy.params)
    model.load_state(decode_state(version.state))
    if isinstance(model, CalLinUCB) and version.recalibrator is not None:
        model.load_recalibrator_state(decode_state(version.recalibrator))
    return model


def initial_version(policy: PolicyRow) -> ModelVersionRow:
    model = new_model(policy.algorithm, len(policy.arms), policy.n_features, policy.params)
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
) -> int:
    """Commit the policy's next model version; returns its number. Call with the lock held.

    Refused (``StaleVersion``, a 409) when the newest stored version is not the one this
    process serves: a version built on an out-of-date model (another process added an arm or
    imported a log meanwhile) must never become the newest."""
    lock_policy(session, runtime.policy_id)
    newest = latest_version(session, runtime.policy_id)
    if newest is not None and newest.version != runtime.version:
        session.rollback()
        raise StaleVersion(
            f"policy {runtime.name!r} has version {newest.version} stored and this process "
            f"serves {runtime.version}; it reloads, try again"
        )
    number = (newest.version if newest else 0) + 1
    session.add(
        ModelVersionRow(
            policy_id=runtime.policy_id,
            version=number,
            reason=reason,
            state=state,
            recalibrator=recalibrator,
            log_position=position,
            n_calibration=n_calibration,
            refit_mark=refit_mark,
            metrics=metrics,
        )
    )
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


def prune_blobs(
    session: Session, policy_id: int, newest: int, keep: int, reason: str | None = None
) -> None:
    """Drop the state blobs of every version (of ``reason``, or any but the initial one) older
    than the newest ``keep``; their rows, numbers and metrics stay: start-up only ever loads the
    newest version and replays the log after it, and the initial version lets anyone replay
    the whole log."""
    which = (
        ModelVersionRow.reason != "initial" if reason is None else ModelVersionRow.reason == reason
    )
    session.execute(
        update(ModelVersionRow)
        .where(
            ModelVersionRow.policy_id == policy_id,
            ModelVersionRow.version <= newest - keep,
            which,
            ModelVersionRow.recalibrator.is_not(None) | (ModelVersionRow.state != b""),
        )
        .values(state=b"", recalibrator=None)
    )
    session.commit()


def snapshot(factory: sessionmaker[Session], runtime: PolicyRuntime) -> int | None:
    """Store the serving model as a new version so start-up replays fewer rewards (``None``
    when another process stored a newer version first: the next sync reloads from it)."""
    try:
        return _store_serving(factory, runtime, "snapshot", only_if_newest=False)
    except StaleVersion:
        return None


def publish(factory: sessionmaker[Session], runtime: PolicyRuntime, keep: int = 20) -> int | None:
    """The elected learner's new version for the other workers to load; ``None`` when another
    process stored a newer version first (the learner then reloads from it). The blobs of all
    but the newest ``keep`` published versions are dropped: their rows (number, log position)
    stay, and the log replays them from an older full version."""
    number = _store_serving(factory, runtime, "publish", only_if_newest=True)
    if number is not None and keep > 0:
        with session_scope(factory) as session:
            prune_blobs(session, runtime.policy_id, number, keep, reason="publish")
    return number


def _store_serving(
    factory: sessionmaker[Session], runtime: PolicyRuntime, reason: str, *, only_if_newest: bool
) -> int | None:
    with runtime.lock, session_scope(factory) as session:
        if only_if_newest:
            lock_policy(session, runtime.policy_id)
            newest = latest_version(session, runtime.policy_id)
            if newest is not None and newest.version != runtime.version:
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
        )
        runtime.version = number
        runtime.updates_since_version = 0
        return number
