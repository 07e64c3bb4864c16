"""Arms added to and retired from a live policy (``POST /policies/{name}/arms``, ``DELETE
/policies/{name}/arms/{arm}``).

Each change is one transaction: the policy's arm list or its ``retired_arms`` parameter, plus
a new model version (reason ``arms``) holding the model with the new arm's prior, at the
serving log position, all under the policy's lock so that no decision or reward slips between.
Other server processes pick the change up with the version. History is kept: an added arm is
appended (every logged ``arm_index`` keeps its meaning), and a retired arm keeps its regression
and learns the rewards still due to it; it is only never chosen again (``eligible_arms``).

Only an added arm changes the model; retiring an arm or bringing a retired one back leaves it
as it is, so that version writes no blob: it points at the newest version's blobs and stands at
its log position (``versions.add_unchanged_version``). An added arm's model is stored within
the database's blob budget (``CALDEC_MAX_BLOB_BYTES``, else 409 ``quota_exceeded``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.orm.attributes import flag_modified

from caldec.models.bandits.arms import with_new_arm
from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.errors import ModelInputError
from caldec.service.bandits import blobs, versions
from caldec.service.bandits.runtime import PolicyRuntime, Registry, reload_into
from caldec.service.bandits.schemas import PolicyOut
from caldec.service.bandits.service import describe_policy, get_runtime
from caldec.service.bandits.tables import PolicyRow
from caldec.service.core.coordination import lock_policy
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict, InvalidInput, NotFound

MAX_ARMS = 1000


def add_arm(
    factory: sessionmaker[Session],
    registry: Registry,
    name: str,
    arm: str,
    *,
    features: list[float] | None = None,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> PolicyOut:
    """Append ``arm`` (a fresh prior; a hybrid policy's scored from ``features`` through the
    shared part), or bring back a retired one (with ``features``: described anew)."""
    with changing(factory, registry, name) as (session, runtime, policy):
        config = policy.config
        retired = list(config.retired_arms or ())
        model = runtime.model
        arms = list(policy.arms)
        rows = _feature_rows(config, features)
        if arm in arms:
            if arm not in retired:
                raise Conflict(f"policy {name!r} already has arm {arm!r}")
            retired.remove(arm)
            if features is not None:
                model = _described(model, arms.index(arm), features)
                rows[arms.index(arm)] = list(features)
        else:
            if len(arms) + 1 > MAX_ARMS:
                raise InvalidInput(f"a policy has at most {MAX_ARMS} arms")
            if config.model == "hybrid" and features is None:
                raise InvalidInput("a hybrid policy's new arm needs its features")
            try:
                described = tuple(tuple(row) for row in [*rows, features or []])
                grown = dataclasses.replace(config, arm_features=described) if rows else config
                grown.check_shape(len(arms) + 1, policy.n_features)
                model = with_new_arm(model, features)
            except ModelInputError as exc:
                raise InvalidInput(str(exc)) from None
            arms.append(arm)
            if features is not None:
                rows.append(list(features))
        return _store(session, registry, runtime, policy, model, arms, retired, budget, rows)


def describe_arm(
    factory: sessionmaker[Session],
    registry: Registry,
    name: str,
    arm: str,
    features: list[float],
    *,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> PolicyOut:
    """A hybrid policy's ``arm`` described by new ``features``: its rewards so far are re-read
    through them (``HybridLinUCB.set_arm_features``), and later scores use them."""
    with changing(factory, registry, name) as (session, runtime, policy):
        if arm not in policy.arms:
            raise NotFound(f"policy {name!r} has no arm {arm!r}")
        rows = _feature_rows(policy.config, features)
        index = policy.arms.index(arm)
        model = _described(runtime.model, index, features)
        rows[index] = list(features)
        retired = list(policy.config.retired_arms or ())
        return _store(
            session, registry, runtime, policy, model, list(policy.arms), retired, budget, rows
        )


def _feature_rows(config: PolicyConfig, features: list[float] | None) -> list[list[float]]:
    """The stored arm features, as lists to change (empty for a disjoint policy, which takes
    no features; a hybrid one's new arm needs them)."""
    if config.model != "hybrid":
        if features is not None:
            raise InvalidInput("arm features are for hybrid policies (model 'hybrid')")
        return []
    if features is not None and len(features) != config.n_arm_features:
        raise InvalidInput(
            f"this policy's arms have {config.n_arm_features} features each, got {len(features)}"
        )
    return [list(row) for row in config.arm_features or ()]


def _described(model: LinUCB, index: int, features: list[float]) -> LinUCB:
    """A copy of the hybrid ``model`` with arm ``index`` described by ``features``."""
    if not isinstance(model, HybridLinUCB):  # pragma: no cover - _feature_rows checked it
        raise InvalidInput("arm features are for hybrid policies (model 'hybrid')")
    copy = type(model).from_state(model.config, model.to_state())
    if isinstance(model, CalLinUCB) and isinstance(copy, CalLinUCB):
        copy.load_recalibrator_state(model.recalibrator_state())
    try:
        copy.set_arm_features(index, features)
    except ModelInputError as exc:
        raise InvalidInput(str(exc)) from None
    return copy


def retire_arm(
    factory: sessionmaker[Session], registry: Registry, name: str, arm: str
) -> PolicyOut:
    """Never choose ``arm`` again (its history and pending rewards are kept)."""
    with changing(factory, registry, name) as (session, runtime, policy):
        if arm not in policy.arms:
            raise NotFound(f"policy {name!r} has no arm {arm!r}")
        retired = list(policy.config.retired_arms or ())
        if arm in retired:
            raise Conflict(f"arm {arm!r} of policy {name!r} is already retired")
        if len(retired) + 1 >= len(policy.arms):
            raise Conflict("the policy's last active arm cannot be retired")
        retired.append(arm)
        return _store(session, registry, runtime, policy, runtime.model, list(policy.arms), retired)


@contextmanager
def changing(
    factory: sessionmaker[Session], registry: Registry, name: str
) -> Iterator[tuple[Session, PolicyRuntime, PolicyRow]]:
    """One transaction under the policy's lock: the session, the runtime brought up to the
    newest stored version, and the policy row (a change is built on the newest model only)."""
    runtime = get_runtime(registry, name)
    with runtime.lock, session_scope(factory) as session:
        yield session, runtime, _current(session, runtime, name)


def _current(session: Session, runtime: PolicyRuntime, name: str) -> PolicyRow:
    """The policy row, with ``runtime`` brought up to the newest stored version first (another
    process may have changed the arms): an arm change is built on the newest model only."""
    lock_policy(session, runtime.policy_id)
    newest = versions.latest_number(session, runtime.policy_id)
    if newest is not None and newest != runtime.version:
        reload_into(session, runtime, replay=True)
    policy = session.get(PolicyRow, runtime.policy_id)
    if policy is None:
        raise NotFound(f"unknown policy {name!r}")
    if runtime.model.config.n_arms != len(policy.arms):
        raise Conflict(f"policy {name!r} is being changed by another process; try again")
    return policy


def _store(
    session: Session,
    registry: Registry,
    runtime: PolicyRuntime,
    policy: PolicyRow,
    model: LinUCB,
    arms: list[str],
    retired: list[str],
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
    arm_features: list[list[float]] | None = None,
) -> PolicyOut:
    """Commit the arm change with its version: ``model`` stored within ``budget`` when it is
    not the serving one, else a version pointing at the newest one's blobs."""
    policy.arms = arms
    changed_params: dict[str, Any] = {"retired_arms": retired}
    if arm_features:
        changed_params["arm_features"] = arm_features
    policy.params = {**policy.params, **changed_params}  # nothing else rewritten
    config = policy.config
    flag_modified(policy, "arms")
    flag_modified(policy, "params")
    metrics: dict[str, Any] = {"arms": arms, "retired_arms": retired}
    changed = model is not runtime.model
    if changed:
        state, recal = blobs.model_blobs(model)
        number = versions.add_version(
            session, runtime, "arms", state, recal, runtime.log_position, runtime.n_calibration,
            runtime.refit_mark, metrics, budget=budget,
        )  # fmt: skip
    else:
        number = versions.add_unchanged_version(session, runtime, "arms", metrics)
    runtime.adopt_version(
        number, model=model, arms=arms, config=config,
        updates_since_version=0 if changed else None,
    )  # fmt: skip
    return describe_policy(session, registry, policy)
