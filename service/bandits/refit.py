"""Refit a CalLinUCB policy's recalibrator on held-out logged rewards (Algorithm 1, step 4).

1. Under the policy's lock, copy the serving regression and note the log position.
2. Read the newest ``calibration_window`` calibration rewards up to that position and compute
   their PIT values: under the *current* regression for held-out events (the regression never
   trained on them), or under the Gaussian logged with the decision for prequential policies.
3. Split them by hash into a fit part and an evaluation part; fit the candidate on the first and
   measure the calibration error (eq. 2) of the raw model, the serving recalibrator and the
   candidate on the second.
4. [ours] Accept the candidate unless it is worse on the evaluation part than the serving one by
   more than ``ACCEPT_TOLERANCE``; store it as a new model version (the copied regression state
   at that log position plus the recalibrator) and swap it into the serving model atomically.
Any failure leaves the serving model as it was.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from models.calibration import calibration_error, gaussian_pit, reliability_curve, sharpness
from models.callinucb import CalLinUCB
from models.linucb import FloatArray
from models.persistence import encode_state
from models.recalibration import Recalibrator
from service.bandits import repository
from service.bandits.runtime import PolicyRuntime, model_blobs
from service.bandits.split import in_evaluation_part
from service.bandits.tables import ModelVersionRow
from service.db import session_scope
from service.errors import RefitUnavailable

log = logging.getLogger("caldec.refit")

ACCEPT_TOLERANCE = 0.005  # in units of eq. 2 with 20 thresholds


@dataclass(frozen=True)
class RefitResult:
    accepted: bool
    model_version: int
    metrics: dict[str, Any]


def _calibration_forecasts(
    runtime: PolicyRuntime, snapshot: CalLinUCB, rows: Any
) -> tuple[FloatArray, FloatArray, FloatArray, list[str]]:
    """Arms, PIT values and forecast stds of the calibration rewards, and their event ids."""
    arms = np.array([row.arm_index for row in rows], dtype=np.int64)
    rewards = np.array([row.reward for row in rows], dtype=np.float64)
    events = [row.event_id for row in rows]
    if runtime.prequential:
        chosen = [row.scores[row.arm_index] for row in rows]
        mean = np.array([s["mean"] for s in chosen], dtype=np.float64)
        std = np.array([s["std"] for s in chosen], dtype=np.float64)
    else:
        contexts = []
        for row in rows:
            x = runtime.context_matrix(row.context)
            contexts.append(x[row.arm_index] if x.ndim == 2 else x)
        mean, std = snapshot.predict_rows(arms, np.array(contexts, dtype=np.float64))
    return arms, gaussian_pit(mean, std, rewards), std, events


def _errors(model: CalLinUCB, arms: Any, pit: Any) -> tuple[float, list[float]]:
    recalibrated = model.recalibrated_pit(arms, pit)
    _, observed = reliability_curve(recalibrated)
    return calibration_error(recalibrated), [float(v) for v in observed]


def refit(factory: sessionmaker[Session], runtime: PolicyRuntime) -> RefitResult:
    """Refit ``runtime``'s recalibrator; raises ``RefitUnavailable`` when it cannot."""
    if not runtime.recalibrates:
        raise RefitUnavailable(f"policy {runtime.name!r} ({runtime.algorithm}) has no recalibrator")
    started = time.perf_counter()
    with runtime.lock:
        serving = runtime.model
        if not isinstance(serving, CalLinUCB):  # pragma: no cover - recalibrates checked above
            raise RefitUnavailable("not a CalLinUCB policy")
        snapshot = CalLinUCB.from_state(serving.config, serving.to_state())
        position, n_calibration = runtime.log_position, runtime.n_calibration
    params = runtime.params
    with session_scope(factory) as session:
        rows = repository.calibration_rows(
            session,
            runtime.policy_id,
            position,
            every_reward=runtime.prequential,
            window=int(params["calibration_window"]),
        )
    if len(rows) < 4:
        raise RefitUnavailable(f"only {len(rows)} calibration rewards logged; need at least 4")
    arms, pit, std, events = _calibration_forecasts(runtime, snapshot, rows)
    eval_fraction = float(params["calibration_eval_fraction"])
    is_eval = np.array([in_evaluation_part(runtime.name, e, eval_fraction) for e in events])
    if is_eval.all() or not is_eval.any():
        raise RefitUnavailable("the calibration rewards do not yet cover both fit and eval parts")
    fit_arms, fit_pit = arms[~is_eval], pit[~is_eval]
    eval_arms, eval_pit = arms[is_eval], pit[is_eval]
    candidate = CalLinUCB.from_state(snapshot.config, snapshot.regression_state())
    candidate.fit_recalibration(fit_arms, fit_pit)
    raw_error = calibration_error(eval_pit)
    serving_error, _ = _errors(snapshot, eval_arms, eval_pit)
    candidate_error, candidate_curve = _errors(candidate, eval_arms, eval_pit)
    accepted = candidate_error <= serving_error + ACCEPT_TOLERANCE
    metrics: dict[str, Any] = {
        "n_fit": int(fit_pit.size),
        "n_eval": int(eval_pit.size),
        "calibration_error_raw": raw_error,
        "calibration_error_serving": serving_error,
        "calibration_error_candidate": candidate_error,
        "calibration_error_before": serving_error,
        "calibration_error_after": candidate_error if accepted else serving_error,
        "reliability_after": candidate_curve,
        "sharpness": sharpness(std[is_eval]),
        "exploration_z": [float(z) for z in candidate.exploration_z(np.zeros(1), np.zeros(1))],
        "log_position": int(position),
        "accepted": bool(accepted),
        "seconds": 0.0,
    }
    metrics["seconds"] = round(time.perf_counter() - started, 4)
    if not accepted:
        log.warning("refit of %s rejected: %s", runtime.name, metrics)
        with runtime.lock:
            runtime.refit_mark = n_calibration
            runtime.last_refit_at = time.monotonic()
        return RefitResult(False, runtime.version, metrics)
    return _store_and_swap(
        factory, runtime, snapshot, candidate.recalibrators_, metrics, position, n_calibration
    )


def _store_and_swap(
    factory: sessionmaker[Session],
    runtime: PolicyRuntime,
    snapshot: CalLinUCB,
    recalibrators: dict[str, Recalibrator],
    metrics: dict[str, Any],
    position: int,
    n_calibration: int,
) -> RefitResult:
    state, _ = model_blobs(snapshot)
    recal_blob = encode_state({k: r.to_state() for k, r in recalibrators.items()})
    with runtime.lock, session_scope(factory) as session:
        newest = repository.latest_version(session, runtime.policy_id)
        number = (newest.version if newest else 0) + 1
        session.add(
            ModelVersionRow(
                policy_id=runtime.policy_id,
                version=number,
                reason="refit",
                state=state,
                recalibrator=recal_blob,
                log_position=position,
                n_calibration=n_calibration,
                refit_mark=n_calibration,
                metrics=metrics,
            )
        )
        session.commit()
        model = runtime.model
        if isinstance(model, CalLinUCB):
            model.set_recalibrators(recalibrators)
        runtime.version = number
        runtime.refit_mark = n_calibration
        runtime.last_refit_at = time.monotonic()
    log.info("refit %s -> version %d: %s", runtime.name, number, metrics)
    return RefitResult(True, number, metrics)


def snapshot(factory: sessionmaker[Session], runtime: PolicyRuntime) -> int:
    """Store the serving model as a new version so start-up replays fewer rewards."""
    with runtime.lock, session_scope(factory) as session:
        state, recal = model_blobs(runtime.model)
        newest = repository.latest_version(session, runtime.policy_id)
        number = (newest.version if newest else 0) + 1
        session.add(
            ModelVersionRow(
                policy_id=runtime.policy_id,
                version=number,
                reason="snapshot",
                state=state,
                recalibrator=recal,
                log_position=runtime.log_position,
                n_calibration=runtime.n_calibration,
                refit_mark=runtime.refit_mark,
                metrics={},
            )
        )
        session.commit()
        runtime.version = number
        runtime.updates_since_version = 0
        return number
