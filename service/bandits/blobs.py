"""The blobs of a bandit policy's model versions: encoding a model's (regression state and
recalibrators as npz), reading a version's (its own, or those of the version it points at:
``blob_version``, for versions that changed no model), comparing them with a model, and the
database's blob budget (``CALDEC_MAX_BLOB_BYTES``), and the pruning of old versions' blobs
(never of one that a kept version points at)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import ColumnElement, func, select, update
from sqlalchemy.orm import Session, object_session

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.linucb import LinUCB
from caldec.models.persistence import decode_state, encode_state
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
from caldec.service.core.errors import QuotaExceeded


def model_blobs(model: LinUCB) -> tuple[bytes, bytes | None]:
    """The regression state and (for CalLinUCB) the recalibrators, as npz blobs."""
    recal = encode_state(model.recalibrator_state()) if isinstance(model, CalLinUCB) else None
    return encode_state(model.regression_state()), recal


def blob_holder(session: Session, version: ModelVersionRow) -> ModelVersionRow | None:
    """The version holding ``version``'s blobs: itself, or the one it points at (``None``
    if that row is gone)."""
    if version.blob_version is None:
        return version
    return session.scalars(
        select(ModelVersionRow).where(
            ModelVersionRow.policy_id == version.policy_id,
            ModelVersionRow.version == version.blob_version,
        )
    ).first()


def blobs_of(
    version: ModelVersionRow, session: Session | None = None
) -> tuple[bytes, bytes | None]:
    """``version``'s regression state and recalibrators, following its pointer (empty state:
    pruned). ``session``: the one to read the pointed-at row with (default: ``version``'s)."""
    if version.blob_version is None:
        return version.state, version.recalibrator
    session = session or object_session(version)
    if session is None:
        raise LookupError(f"version {version.version} is detached: its blobs cannot be read")
    holder = blob_holder(session, version)
    if holder is None:
        raise LookupError(
            f"version {version.version} points at version {version.blob_version}, which is gone"
        )
    return holder.state, holder.recalibrator


def stored_arms(version: ModelVersionRow, session: Session | None = None) -> int:
    """How many arms ``version``'s state was stored with."""
    return int(decode_state(blobs_of(version, session)[0])["theta"].shape[0])


def model_from_version(
    policy: PolicyRow, version: ModelVersionRow, session: Session | None = None
) -> LinUCB:
    """The model ``version`` stored (its own blobs or the ones it points at)."""
    state, recal = blobs_of(version, session)
    model = policy.config.new_model(len(policy.arms), policy.n_features)
    model.load_state(decode_state(state))
    if isinstance(model, HybridLinUCB):  # the arms as described today (the stored parameters)
        for arm, row in enumerate((policy.config.arm_features or ())[: model.config.n_arms]):
            if not np.array_equal(model.arm_features_[arm], row):  # a start-up solve per change
                model.set_arm_features(arm, row)
    if isinstance(model, CalLinUCB) and recal is not None:
        model.load_recalibrator_state(decode_state(recal))
    return model


def holds_model(version: ModelVersionRow, model: LinUCB, session: Session | None = None) -> bool:
    """Whether ``version``'s stored blobs are exactly ``model``'s regression state and
    recalibrators (compared decoded: the npz bytes carry timestamps)."""
    state, recal = blobs_of(version, session)
    if not state:
        return False
    mine, my_recal = _as_stored(model)
    if (recal is None) != (my_recal is None) or not _same(decode_state(state), mine):
        return False
    return recal is None or _same(decode_state(recal), my_recal)


def _as_stored(model: LinUCB) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``model``'s regression state and recalibrators (CalLinUCB) as decoded blobs would read."""
    state = decode_state(encode_state(model.regression_state()))
    if not isinstance(model, CalLinUCB):
        return state, None
    return state, decode_state(encode_state(model.recalibrator_state()))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) or isinstance(b, dict):
        return (
            isinstance(a, dict)
            and isinstance(b, dict)
            and a.keys() == b.keys()
            and all(_same(a[k], b[k]) for k in a)
        )
    x, y = np.asarray(a), np.asarray(b)
    return x.shape == y.shape and x.dtype == y.dtype and bool(np.array_equal(x, y))


def blob_bytes(session: Session) -> int:
    """Bytes of every stored blob of the database (states and recalibrators)."""
    used = session.scalar(
        select(
            func.coalesce(func.sum(func.length(ModelVersionRow.state)), 0)
            + func.coalesce(func.sum(func.length(ModelVersionRow.recalibrator)), 0)
        )
    )
    return int(used or 0)


def check_blob_budget(
    session: Session, new_bytes: int, budget: int, *, freed: int = 0, what: str = "this model"
) -> None:
    """Refuse (``QuotaExceeded``, after rolling ``session`` back) a write of ``new_bytes`` of
    blobs that would take the database's past ``budget`` (``freed``: bytes it drops)."""
    if new_bytes <= 0:
        return
    used = blob_bytes(session)
    if used - freed + new_bytes > budget:
        session.rollback()
        raise QuotaExceeded(
            f"storing {what} ({new_bytes / 2**20:.1f} MiB) would take the model versions' "
            f"blobs of every policy together over the {budget / 2**20:.0f} MiB of "
            "CALDEC_MAX_BLOB_BYTES; delete or reset policies, or lower CALDEC_KEEP_VERSIONS"
        )


def _prunable(
    policy_id: int, newest: int, keep: int, reason: str | None
) -> list[ColumnElement[bool]]:
    """Versions whose blobs pruning drops: older than the newest ``keep``, of ``reason`` (or
    any but the initial one), holding blobs, and pointed at by none of the newest ``keep``."""
    which = (
        ModelVersionRow.reason != "initial" if reason is None else ModelVersionRow.reason == reason
    )
    pointed = select(ModelVersionRow.blob_version).where(
        ModelVersionRow.policy_id == policy_id,
        ModelVersionRow.version > newest - keep,
        ModelVersionRow.blob_version.is_not(None),
    )
    return [
        ModelVersionRow.policy_id == policy_id,
        ModelVersionRow.version <= newest - keep,
        which,
        ModelVersionRow.recalibrator.is_not(None) | (ModelVersionRow.state != b""),
        ModelVersionRow.version.not_in(pointed.scalar_subquery()),
    ]


def prunable_bytes(session: Session, policy_id: int, newest: int, keep: int) -> int:
    freed = session.scalar(
        select(
            func.coalesce(func.sum(func.length(ModelVersionRow.state)), 0)
            + func.coalesce(func.sum(func.length(ModelVersionRow.recalibrator)), 0)
        ).where(*_prunable(policy_id, newest, keep, None))
    )
    return int(freed or 0)


def prune_blobs(
    session: Session, policy_id: int, newest: int, keep: int, reason: str | None = None
) -> None:
    """Drop the state blobs of every version (of ``reason``, or any but the initial one) older
    than the newest ``keep``, except those one of the newest ``keep`` points at; their rows,
    numbers and metrics stay: start-up only ever loads the newest version (and the blobs it
    points at) and replays the log after it, and the initial version lets anyone replay the
    whole log."""
    session.execute(
        update(ModelVersionRow)
        .where(*_prunable(policy_id, newest, keep, reason))
        .values(state=b"", recalibrator=None)
        .execution_options(synchronize_session=False)
    )
    session.commit()
