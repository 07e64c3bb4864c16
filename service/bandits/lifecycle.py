"""A policy's model taken back to an earlier stored version (``POST
/policies/{name}/rollback``) or to its prior (``POST /policies/{name}/reset``), and a policy
archived or brought back (``POST /policies/{name}/archive``, ``.../unarchive``).

Either is one transaction under the policy's lock, like an arm change: a **new** model version
(reason ``rollback`` or ``reset``) whose state is the target's regression and recalibrators,
at the serving log position. So:

* the history is kept: every version, decision and reward stays as it was, and the version
  numbers only grow (a rollback can itself be rolled back);
* the rewards logged after the target version and before the rollback stay in the log but are
  **not** learned by the rolled-back model, now or after a restart (start-up replays only the
  rewards after the newest version's position). Rewards from then on are learned as usual;
* arms added since the target version start from their prior; the policy's arm list and its
  retired arms are today's, not the target's;
* a version whose state blobs were pruned (only the newest ``keep_versions`` keep them, and the
  initial one always does) cannot be a target: 409.

A version whose model is one already stored writes no blob: it points at the version holding
it (``versions.add_shared_version``). That is every archive and unarchive (the newest
version's blobs and log position), a rollback when no arm was added since the target (the
target's blobs), and a reset when the arms are the ones the policy was created with (the
initial version's). Only a rollback across added arms, or a reset after them, stores a model,
within the database's blob budget (``CALDEC_MAX_BLOB_BYTES``, else 409 ``quota_exceeded``).

Other server processes pick the change up with the version, as with any new version.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.orm.attributes import flag_modified

from caldec.models.bandits.arms import with_new_arm
from caldec.models.bandits.linucb import LinUCB
from caldec.service.bandits import blobs, versions
from caldec.service.bandits.arms import changing
from caldec.service.bandits.runtime import PolicyRuntime, Registry
from caldec.service.bandits.schemas import PolicyOut
from caldec.service.bandits.service import describe_policy
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow, RewardRow
from caldec.service.core.errors import Conflict, NotFound


def rollback(
    factory: sessionmaker[Session],
    registry: Registry,
    name: str,
    version: int,
    *,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> PolicyOut:
    """Serve the model of stored ``version`` again, as a new version."""
    with changing(factory, registry, name) as (session, runtime, policy):
        target = versions.version_row(session, policy.id, version)
        if target is None:
            raise NotFound(f"policy {name!r} has no version {version}")
        if target.version == runtime.version and runtime.updates_since_version == 0:
            raise Conflict(f"policy {name!r} already serves version {version} as stored")
        holder = blobs.blob_holder(session, target)
        if holder is None or not holder.state:
            raise Conflict(
                f"version {version} of policy {name!r} no longer holds its model (only the "
                f"newest {runtime.keep_versions} versions, those they point at and the initial "
                "one keep theirs)"
            )
        n_arms = blobs.stored_arms(holder)
        stored = blobs.model_from_version(_as_of(policy, n_arms), holder)
        model = _with_todays_arms(stored, policy)
        metrics = {"to_version": version}
        shares = holder.version if n_arms == len(policy.arms) else None
        return _store(
            session, registry, runtime, policy, model, "rollback", metrics, shares, budget
        )


def reset(
    factory: sessionmaker[Session],
    registry: Registry,
    name: str,
    *,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> PolicyOut:
    """Serve a fresh model (the prior of every arm), as a new version."""
    with changing(factory, registry, name) as (session, runtime, policy):
        model = policy.config.new_model(len(policy.arms), policy.n_features)
        initial = session.scalars(
            select(ModelVersionRow)
            .where(ModelVersionRow.policy_id == policy.id, ModelVersionRow.reason == "initial")
            .order_by(ModelVersionRow.version)
            .limit(1)
        ).first()
        shares = None
        if initial is not None and blobs.holds_model(initial, model):
            shares = initial.version
        return _store(session, registry, runtime, policy, model, "reset", {}, shares, budget)


def archive(
    factory: sessionmaker[Session], registry: Registry, name: str, archived: bool
) -> PolicyOut:
    """Stop (``archived``) or resume serving decisions. An archived policy answers
    ``/choose-arm`` with 409 and is left out of ``GET /policies`` unless asked for; everything
    else stays: its log, its model, rewards for decisions it already made (still learned),
    export, evaluations, rollback. Stored as a version (reason ``archive`` or ``unarchive``)
    so that other processes pick it up; the model is unchanged, so the version points at the
    newest one's blobs and stands at its log position (no blob is written)."""
    with changing(factory, registry, name) as (session, runtime, policy):
        config = policy.config
        if bool(config.archived) == archived:
            state = "archived" if archived else "not archived"
            raise Conflict(f"policy {name!r} is already {state}")
        # the stored parameters as they are, the flag set (nothing else rewritten)
        policy.params = {**policy.params, "archived": archived}
        flag_modified(policy, "params")
        config = policy.config
        number = versions.add_unchanged_version(
            session, runtime, "archive" if archived else "unarchive", {"archived": archived}
        )
        # the serving model (and the rewards it learned since the newest version) is as it was
        runtime.adopt_version(number, config=config)
        return describe_policy(session, registry, policy)


def _as_of(policy: PolicyRow, n_arms: int) -> PolicyRow:
    """The policy with the arm count a version was stored with (its state's shape)."""
    if n_arms == len(policy.arms):
        return policy
    return PolicyRow(
        id=policy.id, name=policy.name, algorithm=policy.algorithm,
        arms=policy.arms[:n_arms], n_features=policy.n_features, params=policy.params,
    )  # fmt: skip


def _with_todays_arms(model: LinUCB, policy: PolicyRow) -> LinUCB:
    """Arms appended since the target version get their prior (arms are only ever appended),
    and a hybrid model's arms today's features."""
    rows = policy.config.arm_features
    while model.config.n_arms < len(policy.arms):
        model = with_new_arm(model, None if rows is None else rows[model.config.n_arms])
    return model


def _store(
    session: Session,
    registry: Registry,
    runtime: PolicyRuntime,
    policy: PolicyRow,
    model: LinUCB,
    reason: str,
    metrics: dict[str, int],
    shares: int | None,
    budget: int,
) -> PolicyOut:
    """Store ``model`` as the new version (``shares``: the version already holding exactly
    its blobs) and serve it."""
    # every reward logged so far stays unlearned, including those this process (a follower,
    # or a learner between passes) has not applied yet: the version stands at the newest
    logged = session.scalar(
        select(func.max(RewardRow.id)).where(RewardRow.policy_id == runtime.policy_id)
    )
    position = max(runtime.log_position, int(logged or 0))
    metrics = {**metrics, "from_version": runtime.version}
    if shares is not None:
        number = versions.add_shared_version(
            session, runtime, reason, shares, position, runtime.n_calibration,
            runtime.n_calibration, metrics,
        )  # fmt: skip
    else:
        state, recal = blobs.model_blobs(model)
        number = versions.add_version(
            session, runtime, reason, state, recal, position, runtime.n_calibration,
            runtime.n_calibration, metrics, budget=budget,
        )  # fmt: skip
    # the next refit waits for refit_every_n fresh points (or refit_every_seconds from now),
    # and uses only rewards after this position (versions.learning_floor)
    runtime.adopt_version(
        number, model=model, log_position=position, refit_mark=runtime.n_calibration,
        updates_since_version=0, refitted=True,
    )  # fmt: skip
    return describe_policy(session, registry, policy)
