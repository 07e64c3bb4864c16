"""Refit a CalLinUCB policy's recalibrator on logged rewards (Algorithm 1, steps 2-4).

1. Under the policy's lock, copy the serving model and note the log position.
2. Read the newest ``calibration_window`` observed rewards up to that position and take their
   predictive forecasts: as logged with the decision (prequential: made before the reward was
   learned), or for a fresh random D_cal under the regression refit without it (holdout).
3. ``models.bandits.refit.refit_recalibrator`` fits a candidate and measures it on held-out events.
4. An accepted candidate is stored as a new model version (the copied regression state at that
   log position plus the recalibrator) and swapped into the serving model atomically.
Any failure leaves the serving model as it was.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.bandits.callinucb import CalLinUCB
from models.bandits.refit import (
    CalibrationLog,
    RefitConfig,
    RefitNotPossible,
    holdout_log,
    refit_recalibrator,
)
from models.calibration.probability import ProbabilityCalibrator
from models.calibration.recalibrators import Recalibrator
from service.bandits import repository
from service.bandits.metrics import REFIT_SECONDS, REFITS
from service.bandits.runtime import PolicyRuntime, model_blobs
from service.bandits.tables import ModelVersionRow
from service.coordination import lock_policy
from service.db import session_scope
from service.errors import Conflict, RefitUnavailable

log = logging.getLogger("caldec.refit")


@dataclass(frozen=True)
class RefitResult:
    accepted: bool
    model_version: int
    metrics: dict[str, Any]


def calibration_log(
    runtime: PolicyRuntime, snapshot: CalLinUCB, rows: Any, n_calibration: int
) -> CalibrationLog:
    """The calibration points of this refit (``models.bandits.refit``): prequential, the forecast each
    decision logged (decisions logged before migration 0005 have none and are skipped); holdout, a
    fresh D_cal of the window, forecast by the regression refit without it."""
    if runtime.prequential:
        rows = [row for row in rows if "forecast_std" in row.scores[row.arm_index]]
    arms = np.array([row.arm_index for row in rows], dtype=np.int64)
    rewards = np.array([row.reward for row in rows], dtype=np.float64)
    events = [row.event_id for row in rows]
    if runtime.prequential:
        chosen = [row.scores[row.arm_index] for row in rows]
        mean = np.array([s["mean"] for s in chosen], dtype=np.float64)
        fstd = np.array([s["forecast_std"] for s in chosen], dtype=np.float64)
        return CalibrationLog(events, arms, mean, fstd, rewards)
    contexts = np.empty((len(rows), runtime.n_features))
    for i, row in enumerate(rows):
        x = runtime.context_matrix(row.context)
        contexts[i] = x[row.arm_index] if x.ndim == 2 else x
    return holdout_log(
        snapshot,
        events,
        arms,
        contexts,
        rewards,
        float(runtime.params["calibration_fraction"]),
        salt=holdout_salt(runtime.params, n_calibration),
    )


def holdout_salt(params: dict[str, Any], n_calibration: int) -> str:
    """A new random partition for every refit, the same on every replay of the log."""
    return f"{params['seed']}:{n_calibration}"


def refit_config(params: dict[str, Any]) -> RefitConfig:
    return RefitConfig(eval_fraction=float(params["calibration_eval_fraction"]))


def refit(factory: sessionmaker[Session], runtime: PolicyRuntime) -> RefitResult:
    """Refit ``runtime``'s recalibrator; raises ``RefitUnavailable`` when it cannot.

    Refits of one policy are coalesced: a request that arrives while one runs waits for it and
    gets its result, and a refit with nothing new logged since the last one returns that one's
    result, instead of fitting (and storing) the same data again. Every run is counted in
    ``caldec_refit_runs`` by result and timed in ``caldec_refit_duration_seconds``.
    """
    generation = runtime.refit_generation
    with runtime.refit_lock:  # one refit of a policy at a time
        if runtime.last_refit is not None:
            joined = runtime.refit_generation != generation  # one finished while we waited
            with runtime.lock:
                same_data = runtime.last_refit_data == (runtime.log_position, runtime.version)
            if joined or same_data:  # the same data again: the same answer, no new version
                return runtime.last_refit  # type: ignore[no-any-return]
        outcome = _counted_refit(factory, runtime)
        with runtime.lock:
            runtime.last_refit_data = (runtime.log_position, runtime.version)
        runtime.last_refit = outcome
        runtime.refit_generation += 1
        return outcome


def _counted_refit(factory: sessionmaker[Session], runtime: PolicyRuntime) -> RefitResult:
    started = time.perf_counter()
    result = "failed"
    try:
        outcome = _refit(factory, runtime)
        result = "accepted" if outcome.accepted else "rejected"
        return outcome
    except RefitUnavailable:
        result = "unavailable"
        raise
    finally:
        REFITS.labels(runtime.name, result).inc()
        REFIT_SECONDS.labels(runtime.name).observe(time.perf_counter() - started)


def _refit(factory: sessionmaker[Session], runtime: PolicyRuntime) -> RefitResult:
    if not runtime.recalibrates:
        raise RefitUnavailable(f"policy {runtime.name!r} ({runtime.algorithm}) has no recalibrator")
    started = time.perf_counter()
    with runtime.lock:
        serving = runtime.model
        if not isinstance(serving, CalLinUCB):  # pragma: no cover - recalibrates checked above
            raise RefitUnavailable("not a CalLinUCB policy")
        snapshot = CalLinUCB.from_state(serving.config, serving.to_state())
        position, n_calibration = runtime.log_position, runtime.n_calibration
    with session_scope(factory) as session:
        rows = repository.calibration_rows(
            session, runtime.policy_id, position, window=int(runtime.params["calibration_window"])
        )
    try:
        outcome = refit_recalibrator(
            snapshot,
            str(runtime.params["seed"]),
            calibration_log(runtime, snapshot, rows, n_calibration),
            refit_config(runtime.params),
        )
    except RefitNotPossible as exc:
        with runtime.lock:  # wait for the next trigger before trying again
            runtime.refit_mark = n_calibration
            runtime.last_refit_at = time.monotonic()
        raise RefitUnavailable(str(exc)) from exc
    metrics = {**outcome.metrics, "log_position": int(position)}
    metrics["seconds"] = round(time.perf_counter() - started, 4)
    if not outcome.accepted:
        log.warning("refit of %s rejected: %s", runtime.name, metrics)
        with runtime.lock:
            runtime.refit_mark = n_calibration
            runtime.last_refit_at = time.monotonic()
        return RefitResult(False, runtime.version, metrics)
    return _store_and_swap(
        factory,
        runtime,
        snapshot,
        (outcome.recalibrators, outcome.calibrators),
        metrics,
        position,
        n_calibration,
    )


def _store_and_swap(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    snapshot: CalLinUCB,
    fitted: tuple[dict[str, Recalibrator], dict[str, ProbabilityCalibrator]],
    metrics: dict[str, Any],
    position: int,
    n_calibration: int,
) -> RefitResult:
    snapshot.set_recalibrators(*fitted)
    state, recal_blob = model_blobs(snapshot)
    with runtime.lock, session_scope(factory) as session:
        number = _add_version(
            session,
            runtime,
            "refit",
            state,
            recal_blob,
            position,
            n_calibration,
            n_calibration,
            metrics,
        )
        model = runtime.model
        if isinstance(model, CalLinUCB):
            model.set_recalibrators(*fitted)
        runtime.version = number
        runtime.refit_mark = n_calibration
        runtime.last_refit_at = time.monotonic()
    log.info("refit %s -> version %d: %s", runtime.name, number, metrics)
    return RefitResult(True, number, metrics)


def _add_version(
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
    """Commit the policy's next model version; returns its number. Call with the lock held."""
    lock_policy(session, runtime.policy_id)
    newest = repository.latest_version(session, runtime.policy_id)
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


def snapshot(factory: sessionmaker[Session], runtime: PolicyRuntime) -> int:
    """Store the serving model as a new version so start-up replays fewer rewards."""
    number = _store_serving(factory, runtime, "snapshot", only_if_newest=False)
    assert number is not None
    return number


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
            newest = repository.latest_version(session, runtime.policy_id)
            if newest is not None and newest.version != runtime.version:
                return None
        state, recal = model_blobs(runtime.model)
        number = _add_version(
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
