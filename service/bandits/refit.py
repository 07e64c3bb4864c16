"""Refit a CalLinUCB policy's recalibrator on logged rewards (Algorithm 1, steps 2-4).

1. Under the policy's lock, copy the serving model and note the log position.
2. Read the newest ``calibration_window`` observed rewards up to that position and take their
   predictive forecasts: as logged with the decision (prequential: made before the reward was
   learned), or for a fresh random D_cal under the regression refit without it (holdout).
3. The policy's driver (``models.bandits.serving.ServedPolicy``) fits a candidate and
   measures it on held-out events.
4. An accepted candidate is stored as a new model version (the copied regression state at that
   log position plus the recalibrator) and swapped into the serving model atomically.
Every refit that fits a candidate, accepted or rejected, is stored as a refit attempt (``GET
/policies/{name}/refits``) with its before/after calibration. Any failure leaves the serving
model as it was.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.refit import CalibrationLog, RefitNotPossible, RefitOutcome
from caldec.service.bandits import blobs, repository, versions
from caldec.service.bandits.metrics import REFIT_SECONDS, REFITS
from caldec.service.bandits.runtime import PolicyRuntime, load_runtime
from caldec.service.bandits.tables import RefitAttemptRow
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict, NotFound, QuotaExceeded, RefitUnavailable

log = logging.getLogger("caldec.refit")


@dataclass(frozen=True)
class RefitResult:
    accepted: bool
    model_version: int  # the version serving after the refit: the one it stored, or the kept one
    metrics: dict[str, Any]

    @property
    def detail(self) -> str:
        """What the refit did, in words."""
        before = self.metrics.get("calibration_error_serving")
        after = self.metrics.get("calibration_error_candidate")
        errors = f"held-out calibration error {_number(before)} -> {_number(after)}"
        if self.accepted:
            return f"accepted ({errors}): stored and serving as version {self.model_version}"
        return (
            f"rejected ({errors}, not better than the serving recalibrator): "
            f"version {self.model_version} keeps serving"
        )


def _number(value: Any) -> str:
    return f"{value:.4f}" if isinstance(value, int | float) else "n/a"


def calibration_log(
    runtime: PolicyRuntime, snapshot: CalLinUCB, rows: Any, n_calibration: int
) -> CalibrationLog:
    """The calibration points of this refit from the logged window: prequential, the forecast
    each decision logged (decisions logged before migration 0005 have none and are skipped);
    holdout, a fresh D_cal of the window, forecast by the regression refit without it."""
    prequential = runtime.serving.prequential
    if prequential:
        rows = [row for row in rows if "forecast_std" in _chosen_score(row, runtime.arms)]
    arms = np.array([row.arm_index for row in rows], dtype=np.int64)
    rewards = np.array([row.reward for row in rows], dtype=np.float64)
    events = [row.event_id for row in rows]
    if prequential:
        chosen = [_chosen_score(row, runtime.arms) for row in rows]
        mean = np.array([s["mean"] for s in chosen], dtype=np.float64)
        fstd = np.array([s["forecast_std"] for s in chosen], dtype=np.float64)
        return runtime.calibration_log(
            snapshot, events, arms, rewards, forecasts=(mean, fstd), n_calibration=n_calibration
        )
    contexts = np.empty((len(rows), runtime.n_features))
    for i, row in enumerate(rows):
        x = runtime.context_matrix(row.context)
        contexts[i] = x[row.arm_index] if x.ndim == 2 else x
    return runtime.calibration_log(
        snapshot, events, arms, rewards, contexts=contexts, n_calibration=n_calibration
    )


def _chosen_score(row: Any, arms: list[str]) -> dict[str, Any]:
    """The chosen arm's logged score (a decision among eligible arms logs only theirs)."""
    scores, name = row.scores, arms[row.arm_index]
    if row.arm_index < len(scores) and scores[row.arm_index].get("arm") == name:
        return dict(scores[row.arm_index])
    return next((dict(s) for s in scores if s.get("arm") == name), {})


def refit_named(
    factory: sessionmaker[Session], name: str, budget: int = versions.DEFAULT_MAX_BLOB_BYTES
) -> RefitResult:
    """Refit the stored policy ``name`` in this process (``caldec refit``): load it from the
    database, refit, and store the accepted version (within the blob ``budget``) for the
    servers to pick up."""
    with factory() as session:
        row = repository.policy_by_name(session, name)
        if row is None:
            raise NotFound(f"unknown policy {name!r}")
        runtime = load_runtime(session, row)
    return run_refit(factory, runtime, budget)


def run_refit(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    budget: int = versions.DEFAULT_MAX_BLOB_BYTES,
) -> RefitResult:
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
        outcome = _counted_refit(factory, runtime, budget)
        with runtime.lock:
            runtime.last_refit_data = (runtime.log_position, runtime.version)
        runtime.last_refit = outcome
        runtime.refit_generation += 1
        return outcome


def _counted_refit(
    factory: sessionmaker[Session], runtime: PolicyRuntime, budget: int
) -> RefitResult:
    started = time.perf_counter()
    result = "failed"
    try:
        outcome = _refit(factory, runtime, budget)
        result = "accepted" if outcome.accepted else "rejected"
        return outcome
    except RefitUnavailable:
        result = "unavailable"
        raise
    finally:
        REFITS.labels(runtime.name, result).inc()
        REFIT_SECONDS.labels(runtime.name).observe(time.perf_counter() - started)


def _refit(factory: sessionmaker[Session], runtime: PolicyRuntime, budget: int) -> RefitResult:
    if not runtime.recalibrates:
        raise RefitUnavailable(f"policy {runtime.name!r} ({runtime.algorithm}) has no recalibrator")
    started = time.perf_counter()
    with runtime.lock:
        serving = runtime.model
        if not isinstance(serving, CalLinUCB):  # pragma: no cover - recalibrates checked above
            raise RefitUnavailable("not a CalLinUCB policy")
        snapshot = type(serving).from_state(serving.config, serving.to_state())
        position, n_calibration = runtime.log_position, runtime.n_calibration
    with session_scope(factory) as session:
        rows = repository.calibration_rows(
            session, runtime.policy_id, position, window=runtime.serving.calibration_window,
            after=versions.learning_floor(session, runtime.policy_id),
        )  # fmt: skip
    try:
        outcome = runtime.fit_candidate(
            snapshot, calibration_log(runtime, snapshot, rows, n_calibration)
        )
    except RefitNotPossible as exc:
        _tried(runtime, n_calibration)  # wait for the next trigger before trying again
        raise RefitUnavailable(str(exc)) from exc
    metrics = {**outcome.metrics, "log_position": int(position)}
    metrics["seconds"] = round(time.perf_counter() - started, 4)
    if not outcome.accepted:
        log.warning("refit of %s rejected: %s", runtime.name, metrics)
        _tried(runtime, n_calibration)  # first: a failed write below must not refit at once
        _record_alone(factory, runtime, runtime.version, position, n_calibration, metrics)
        return RefitResult(False, runtime.version, metrics)
    try:
        return _store_and_swap(
            factory, runtime, snapshot, outcome, metrics, position, n_calibration, budget
        )
    except (Conflict, QuotaExceeded) as exc:  # accepted, but not stored: kept as not adopted
        refused = {**metrics, "not_stored": exc.message}
        _record_alone(factory, runtime, runtime.version, position, n_calibration, refused)
        raise


def _record(
    session: Session,
    runtime: PolicyRuntime,
    accepted: bool,
    version: int,
    position: int,
    n_calibration: int,
    metrics: dict[str, Any],
) -> None:
    """Add one refit attempt to ``session`` (the caller commits)."""
    session.add(
        RefitAttemptRow(
            policy_id=runtime.policy_id, accepted=accepted, model_version=version,
            log_position=position, n_calibration=n_calibration, metrics=metrics,
        )
    )  # fmt: skip


def _record_alone(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    version: int,
    position: int,
    n_calibration: int,
    metrics: dict[str, Any],
) -> None:
    """Commit an attempt that stored no version (rejected, or refused when storing)."""
    with session_scope(factory) as session:
        _record(session, runtime, False, version, position, n_calibration, metrics)
        session.commit()


def _tried(runtime: PolicyRuntime, n_calibration: int) -> None:
    with runtime.lock:
        runtime.refit_mark = n_calibration
        runtime.last_refit_at = time.monotonic()


def _store_and_swap(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    snapshot: CalLinUCB,
    outcome: RefitOutcome,
    metrics: dict[str, Any],
    position: int,
    n_calibration: int,
    budget: int,
) -> RefitResult:
    snapshot.set_recalibrators(outcome.recalibrators, outcome.calibrators)
    state, recal_blob = blobs.model_blobs(snapshot)
    with runtime.lock, session_scope(factory) as session:
        if snapshot.config.n_arms != runtime.model.config.n_arms:  # an arm came meanwhile
            raise versions.StaleVersion(
                f"an arm of {runtime.name!r} was added during the refit; the next refit has it"
            )
        # the attempt commits with its version (add_version numbers it the served one's next,
        # or refuses and rolls both back)
        _record(session, runtime, True, runtime.version + 1, position, n_calibration, metrics)
        number = versions.add_version(
            session,
            runtime,
            "refit",
            state,
            recal_blob,
            position,
            n_calibration,
            n_calibration,
            metrics,
            budget=budget,
        )
        runtime.adopt(outcome)  # the refit's recalibrators, into the serving model
        runtime.adopt_version(number, refit_mark=n_calibration, refitted=True)
    log.info("refit %s -> version %d: %s", runtime.name, number, metrics)
    return RefitResult(True, number, metrics)
