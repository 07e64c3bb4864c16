"""Create or warm-start a policy from logged feedback another system collected (``caldec
import``).

The imported rounds become part of the policy's own log: a decision row per round (the
logged action, the *logging* policy's propensity, the importing policy's forecast of the logged
arm at that point) and its reward (``source="import"``). The policy then learns them as it
learns every logged reward. The import stores a model version that has learned them (at the
import's last reward), so a running server reloads within ``CALDEC_SYNC_INTERVAL_SECONDS``
and a restart replays nothing twice. So the log stays the one source of truth (a restart
rebuilds the same model), exported logs keep the true propensities, and an off-policy
evaluation of the policy's log sees where its rounds came from.

How a policy learns from actions another policy chose: each arm's ridge regression learns the
rewards of the rows on which that arm was played (``models/bandits/offline.py`` says why that is
unbiased for a well-specified model); the forecast logged with each imported row is made by the
model before it learns that row, so CalLinUCB calibrates on honest prequential points.

Every round passes the API's rules (``import_stage.check_chunk``): event ids by the API's name
rule, unique in the file and unused by the policy; contexts within the policy's
``feature_bound``; rewards within its reward rules; and ``models.ope.log_checks`` (actions and
eligible sets in range, propensities that are probabilities, distributions that sum to one). A
bad round refuses the whole file with one line naming its line or row; nothing is written.

Two passes, in constant memory, all or nothing:

1. *Stage* (``service.bandits.import_stage``; no write lock on the database): the file is
   read ``CHUNK_ROUNDS`` rounds at a time; each chunk is checked, scored and learned by a copy
   of the policy's model, and its rows go to a temporary table of this connection (on disk:
   SQLite's temp store, PostgreSQL's temp buffers), which also finds repeated event ids.
2. *Write* (one short transaction): under the policy's ordering lock (PostgreSQL's advisory
   lock, what the reward path takes; SQLite's write lock, taken at once with
   ``BEGIN IMMEDIATE`` after the ``<file>.writes`` queue that elected workers share), the staged
   rows are copied into ``decisions`` and ``rewards`` with two ``INSERT ... SELECT`` and the new
   version is committed with them. Rewards the server logged for this policy during the stage
   are learned on top (ridge regression's sums do not depend on order); a policy that got a new
   model version meanwhile other than a checkpoint (a refit, an arm change) is staged again.

With ``--create`` the policy is made by ``service.create_policy`` (its name check and the
``max_policies`` / ``max_model_bytes`` quotas, the same 409 ``quota_exceeded``) inside the write
transaction, so a refused import leaves no policy behind; the quotas are also checked before
the stage, so a refusal comes at once.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import CHUNK_ROUNDS, BanditLog, LogShape, LogStream, MemoryStream
from caldec.service.bandits import blobs, repository, versions
from caldec.service.bandits.import_stage import (
    EVENT_ID,
    Staged,
    Staging,
    connection,
    copy_staged,
    stage,
)
from caldec.service.bandits.runtime import PolicyRuntime, Registry, load_runtime
from caldec.service.bandits.schemas import PolicyCreate
from caldec.service.bandits.tables import ModelVersionRow, RewardRow
from caldec.service.core.coordination import Coordination, lock_policy, sqlite_file
from caldec.service.core.errors import Conflict, InvalidInput, NotFound

# versions that only checkpoint the log (the same model as a replay up to their position):
# one stored during the stage does not make the staged forecasts stale
CHECKPOINTS = frozenset({"snapshot", "publish"})
ATTEMPTS = 3


@dataclass(frozen=True)
class ImportResult:
    policy: str
    created: bool
    rounds: int
    skipped_without_propensity: int
    model_version: int
    write_seconds: float  # how long the write transaction held the policy's writes


def arm_names(shape: LogShape | BanditLog) -> list[str]:
    if shape.action_names:
        return list(shape.action_names)
    return [str(a) for a in range(shape.n_actions)]


def import_log(
    factory: sessionmaker[Session],
    log: LogStream | BanditLog,
    name: str,
    *,
    create: PolicyCreate | None = None,
    event_prefix: str = "",
    max_policies: int | None = None,
    max_model_bytes: int | None = None,
    chunk_rounds: int = CHUNK_ROUNDS,
    progress: Callable[[int], None] | None = None,
) -> ImportResult:
    """Append ``log``'s rounds to policy ``name`` (made from ``create`` if given, within the
    quotas). Rounds without a logged propensity are imported too (they train, but evaluation
    skips them). ``progress(rounds staged)`` after each chunk."""
    stream = log if isinstance(log, LogStream) else MemoryStream(log)
    shape = stream.shape
    if event_prefix and not EVENT_ID.fullmatch(f"{event_prefix}x"):
        raise InvalidInput("--event-prefix may hold only A-Z a-z 0-9 _ . : -")
    engine: Engine = factory.kw["bind"]
    for _ in range(ATTEMPTS):
        with connection(engine) as conn:
            staging = Staging(conn)
            try:
                with Session(bind=conn, join_transaction_mode="control_fully") as session:
                    runtime, policy_id = _prepare(
                        session, name, create, shape, max_policies, max_model_bytes
                    )
                    staged = stage(
                        session, staging, stream, runtime, policy_id, event_prefix,
                        chunk_rounds, progress,
                    )  # fmt: skip
                    written = _write(
                        engine, session, staging, runtime, create, staged,
                        max_policies, max_model_bytes,
                    )  # fmt: skip
            finally:
                staging.drop()
        if written is not None:
            version, seconds = written
            return ImportResult(
                name, create is not None, staged.rounds, staged.skipped, version, seconds
            )
    raise Conflict(
        f"policy {name!r} stored new model versions (a refit or an arm change) while the import "
        f"was prepared, {ATTEMPTS} times; run the import again"
    )


def _prepare(
    session: Session,
    name: str,
    create: PolicyCreate | None,
    shape: LogShape,
    max_policies: int | None,
    max_model_bytes: int | None,
) -> tuple[PolicyRuntime, int | None]:
    """The runtime the rounds are staged with (the policy as served now, or a new one) and
    the policy's id (``None``: made at the write)."""
    policy = repository.policy_by_name(session, name)
    if create is None:
        if policy is None:
            raise NotFound(f"unknown policy {name!r} (pass --create to make it)")
        _check_shape(name, len(policy.arms), policy.n_features, shape)
        runtime = load_runtime(session, policy)
        session.rollback()  # no snapshot of the database is held while staging
        return runtime, policy.id
    if policy is not None:
        raise Conflict(f"policy {name!r} already exists (leave out --create to warm-start it)")
    _check_shape(name, len(create.arms), create.n_features, shape)
    runtime = _create(session, create, max_policies, max_model_bytes)
    session.rollback()  # a trial: the quotas say no now rather than after the stage
    return runtime, None


def _check_shape(name: str, n_arms: int, n_features: int, shape: LogShape) -> None:
    if n_arms != shape.n_actions or n_features != shape.n_features:
        raise InvalidInput(
            f"the log has {shape.n_actions} actions and {shape.n_features} features; policy "
            f"{name!r} has {n_arms} arms and {n_features} features"
        )


def _create(
    session: Session,
    create: PolicyCreate,
    max_policies: int | None,
    max_model_bytes: int | None,
) -> PolicyRuntime:
    """``create_policy`` (its checks, quotas and messages) inside this session's transaction:
    its commit only releases a savepoint."""
    from caldec.service.bandits.service import create_policy

    if session.get_bind().dialect.name == "sqlite":
        _begin_sqlite(session, "BEGIN")  # else pysqlite's first SAVEPOINT would be the commit
    inner = sessionmaker(
        bind=session.connection(), join_transaction_mode="create_savepoint", expire_on_commit=False
    )
    registry = Registry()
    create_policy(
        inner, registry, create, max_policies=max_policies, max_model_bytes=max_model_bytes
    )
    runtime = registry.get(create.name)
    if runtime is None:  # pragma: no cover - create_policy always serves what it made
        raise LookupError(f"policy {create.name!r} was not created")
    return runtime


def _begin_sqlite(session: Session, statement: str) -> None:
    """Open SQLite's transaction now (pysqlite opens one only before its first INSERT,
    UPDATE or DELETE, and a SAVEPOINT outside one would commit on release)."""
    conn = session.connection()
    driver = conn.connection.dbapi_connection
    if driver is not None and not getattr(driver, "in_transaction", True):
        conn.exec_driver_sql(statement)


def _sqlite_writes(engine: Engine) -> AbstractContextManager[None]:
    """The ``<file>.writes`` queue that elected workers take before every write (a plain
    server ignores it and waits on SQLite's lock, which ``BEGIN IMMEDIATE`` takes)."""
    if sqlite_file(str(engine.url)) is None:
        return nullcontext()
    return Coordination(engine, "elected").sqlite_writes()


def _write(
    engine: Engine,
    session: Session,
    staging: Staging,
    runtime: PolicyRuntime,
    create: PolicyCreate | None,
    staged: Staged,
    max_policies: int | None,
    max_model_bytes: int | None,
) -> tuple[int, float] | None:
    """Pass 2: the staged rows into the log and the new version, in one transaction; ``None``
    when the policy changed under the stage (stage again)."""
    sqlite = engine.dialect.name == "sqlite"
    with _sqlite_writes(engine):
        began = time.monotonic()
        if sqlite:  # the write lock now (waiting out the busy timeout), not at the first insert
            _begin_sqlite(session, "BEGIN IMMEDIATE")
        if create is not None:
            made = _create(session, create, max_policies, max_model_bytes)
            runtime.policy_id = made.policy_id
        else:
            lock_policy(session, runtime.policy_id)
            if not _still_current(session, runtime):
                session.rollback()
                return None
        try:
            copy_staged(session, staging.table, runtime, staged.forecast_version)
        except IntegrityError as exc:
            session.rollback()
            raise Conflict(
                "an event id of the log was used by the policy while the import was prepared "
                "(give another --event-prefix)"
            ) from exc
        runtime.log_position = int(
            session.scalar(
                select(func.max(RewardRow.id)).where(RewardRow.policy_id == runtime.policy_id)
            )
            or 0
        )
        state, recal = blobs.model_blobs(runtime.model)
        version = versions.add_version(
            session,
            runtime,
            "import",
            state,
            recal,
            runtime.log_position,
            runtime.n_calibration,
            runtime.refit_mark,
            {"imported": staged.rounds},
        )  # commits the rows and the version together
        return version, time.monotonic() - began


def _still_current(session: Session, runtime: PolicyRuntime) -> bool:
    """Whether the staged rows still fit the policy: no version newer than the staged one but
    checkpoints; then the rewards logged since the stage began are learned on top."""
    newest = versions.latest_version(session, runtime.policy_id)
    if newest is None:
        return False
    if newest.version != runtime.version:
        reasons = set(
            session.scalars(
                select(ModelVersionRow.reason).where(
                    ModelVersionRow.policy_id == runtime.policy_id,
                    ModelVersionRow.version > runtime.version,
                )
            )
        )
        if not reasons <= CHECKPOINTS:
            return False
        runtime.adopt_version(newest.version)
    for row in repository.rewards_after(session, runtime.policy_id, runtime.log_position):
        try:
            runtime.apply_reward(
                row.id, row.arm_index, row.context, row.reward, row.is_calibration, row.source
            )
        except ModelInputError as exc:  # as the server does: flagged, skipped, not fatal
            runtime.log_position = max(runtime.log_position, row.id)
            repository.quarantine_reward(session, row.id, str(exc))
    return True
