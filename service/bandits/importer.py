"""Create or warm-start a policy from logged feedback another system collected (``caldec
import``).

The imported rounds become part of the policy's own log: a decision row per round (the
logged action, the *logging* policy's propensity, the importing policy's forecast of the logged
arm at that point) and its reward (``source="import"``). The policy then learns them as it
learns every logged reward. The import stores a model version that has learned them (at the
import's last reward), so a running server reloads within ``CALDEC_SYNC_INTERVAL_SECONDS``
and a restart replays nothing twice; writers of the policy wait while the import runs. So the
log stays the one source of truth (a restart rebuilds the same model), exported logs keep the
true propensities, and an off-policy evaluation of the policy's log sees where its rounds came
from.

How a policy learns from actions another policy chose: each arm's ridge regression learns the
rewards of the rows on which that arm was played (``models/bandits/offline.py`` says why that is
unbiased for a well-specified model); the forecast logged with each imported row is made by the
model before it learns that row, so CalLinUCB calibrates on honest prequential points.

Everything is checked before anything is written, and the rows are written in one
transaction: a bad file or a taken event id writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, insert, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import BanditLog
from caldec.service.bandits import repository, versions
from caldec.service.bandits.runtime import load_runtime
from caldec.service.bandits.schemas import PolicyCreate
from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardRow
from caldec.service.coordination import lock_policy
from caldec.service.db import utcnow
from caldec.service.errors import Conflict, InvalidInput, NotFound


@dataclass(frozen=True)
class ImportResult:
    policy: str
    created: bool
    rounds: int
    skipped_without_propensity: int
    model_version: int


def arm_names(log: BanditLog) -> list[str]:
    return list(log.action_names) if log.action_names else [str(a) for a in range(log.n_actions)]


def import_log(
    factory: sessionmaker[Session],
    log: BanditLog,
    name: str,
    *,
    create: PolicyCreate | None = None,
    event_prefix: str = "",
) -> ImportResult:
    """Append ``log``'s rounds to policy ``name`` (made from ``create`` if given). Rounds
    without a logged propensity are imported too (they train, but evaluation skips them)."""
    skipped = int(np.count_nonzero(~np.isfinite(log.pscores)))
    d = int(log.contexts.shape[-1])
    with factory() as session:
        policy = repository.policy_by_name(session, name)
        created = False
        if policy is None:
            if create is None:
                raise NotFound(f"unknown policy {name!r} (pass --create to make it)")
            policy = PolicyRow(
                name=create.name,
                algorithm=create.algorithm,
                arms=list(create.arms),
                n_features=create.n_features,
                params=create.resolved_params(),
            )
            session.add(policy)
            session.flush()
            session.add(versions.initial_version(policy))
            session.flush()
            created = True
        elif create is not None:
            raise Conflict(f"policy {name!r} already exists (leave out --create to warm-start it)")
        else:  # writers of this policy wait until the import commits (its model is built on
            # every reward logged before it, and the version it stores says so)
            lock_policy(session, policy.id)
            session.execute(
                update(PolicyRow).where(PolicyRow.id == policy.id).values(name=PolicyRow.name)
            )  # SQLite: take the write lock now, before reading the log
        if len(policy.arms) != log.n_actions or policy.n_features != d:
            raise InvalidInput(
                f"the log has {log.n_actions} actions and {d} features; policy {name!r} has "
                f"{len(policy.arms)} arms and {policy.n_features} features"
            )
        runtime = load_runtime(session, policy)
        _check_bounds(runtime.rules, log)
        events = [f"{event_prefix}{e}" for e in log.event_ids]
        if len(set(events)) != len(events):
            raise InvalidInput("the log repeats an event id (give --event-prefix per file)")
        if any(len(e) > 128 for e in events):
            raise InvalidInput("an event id is longer than 128 characters")
        taken = session.scalars(
            select(DecisionRow.event_id).where(DecisionRow.event_id.in_(events[:1000]))
        ).first()
        if taken is not None:
            raise Conflict(f"event_id {taken!r} was already used (give another --event-prefix)")
        decisions, rewards = _rows(runtime, log, events, policy.id)
        try:
            for start in range(0, len(decisions), 1000):
                chunk = decisions[start : start + 1000]
                session.execute(insert(DecisionRow), chunk)
            rows = session.execute(
                select(DecisionRow.event_id, DecisionRow.id).where(
                    DecisionRow.policy_id == policy.id, DecisionRow.model_version == -1
                )
            ).all()
            by_event = dict(rows)
            ids = [by_event[e] for e in events]
            for reward, decision_id in zip(rewards, ids, strict=True):
                reward["decision_id"] = decision_id
            for start in range(0, len(rewards), 1000):
                session.execute(insert(RewardRow), rewards[start : start + 1000])
            session.execute(
                update(DecisionRow)
                .where(DecisionRow.policy_id == policy.id, DecisionRow.model_version == -1)
                .values(model_version=runtime.version)
            )
            session.flush()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict("an event id of the log is already in the database") from exc
        # a version holding the model that learned the import, at the import's last reward:
        # running servers see a newer version and reload (a restart replays nothing twice)
        runtime.log_position = int(
            session.scalar(select(func.max(RewardRow.id)).where(RewardRow.policy_id == policy.id))
            or 0
        )
        state, recal = versions.model_blobs(runtime.model)
        version = versions.add_version(
            session,
            runtime,
            "import",
            state,
            recal,
            runtime.log_position,
            runtime.n_calibration,
            runtime.refit_mark,
            {"imported": log.n},
        )  # fmt: skip  (commits the rows and the version together)
    return ImportResult(name, created, log.n, skipped, version)


def _rows(
    runtime: Any, log: BanditLog, events: list[str], policy_id: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Decision and reward rows for every round, scored by the model as it learns them in
    order (the scores are the prequential forecast a refit calibrates on)."""
    model = runtime.model
    arms = runtime.arms
    now = utcnow()
    decisions, rewards = [], []
    per_arm = log.contexts.ndim == 3
    for i in range(log.n):
        x = log.contexts[i]
        arm = int(log.actions[i])
        row = x[arm] if per_arm else x
        # only the logged arm's forecast is a calibration point: score that one (O(d^2), not
        # O(K d^2)); every arm's logged probability is kept where the log has them
        mean, std = model.predict_rows([arm], row[None, :])
        chosen: dict[str, Any] = {"arm": arms[arm], "mean": float(mean[0]), "std": float(std[0])}
        if isinstance(model, CalLinUCB):
            _, fstd = model.forecast_rows([arm], row[None, :])
            chosen["forecast_std"] = float(fstd[0])
        score_rows = [chosen]
        listed = None if log.eligible is None else log.eligible[i]
        probabilities = None  # the scored (eligible) arms', in the policy's order
        if log.action_dist is not None:
            row_dist = log.action_dist[i]
            probabilities = (row_dist if listed is None else row_dist[sorted(listed)]).tolist()
        context: Any = {a: x[j].tolist() for j, a in enumerate(arms)} if per_arm else x.tolist()
        p = float(log.pscores[i])
        eligible = None if log.eligible is None else log.eligible[i]
        decisions.append(
            {
                "event_id": events[i],
                "policy_id": policy_id,
                "context": context,
                "arm": arms[arm],
                "arm_index": arm,
                "scores": score_rows,
                "model_version": -1,  # marks this import's rows until they are all written
                "is_calibration": False,
                "created_at": now,
                "settled": None if runtime.rules.window is None else True,
                "probability": p if np.isfinite(p) else None,
                "eligible": None if eligible is None else [arms[j] for j in eligible],
                "probabilities": probabilities,
            }
        )
        rewards.append(
            {"policy_id": policy_id, "reward": float(log.rewards[i]), "source": "import",
             "created_at": now}
        )  # fmt: skip
        try:
            runtime.learn(arm, row, float(log.rewards[i]))
        except ModelInputError as exc:
            raise InvalidInput(f"round {i} ({log.event_ids[i]}): {exc}") from exc
    return decisions, rewards


def _check_bounds(rules: Any, log: BanditLog) -> None:
    """The policy's input bounds, as ``/choose-arm`` and the reward webhook check them."""
    bound = rules.feature_bound
    if float(np.abs(log.contexts).max()) > bound:
        raise InvalidInput(f"context values must lie in [-{bound:g}, {bound:g}] (feature_bound)")
    for i, r in enumerate(log.rewards):
        why = rules.reward_error(float(r))
        if why is not None:
            raise InvalidInput(f"round {i} ({log.event_ids[i]}): the policy {why}")
