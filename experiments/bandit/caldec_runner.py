"""caldec's own policies in process, exactly as the server runs them.

The loop mirrors the service: the same parameter defaults (``PolicyCreate``), the same hashed
held-out split and tie-breaking seeds, rewards of held-out events kept from the regression, and
an inline refit (``models.refit.refit_recalibrator``) every ``refit_every_n`` calibration
rewards. A sequential HTTP replay of the same stream therefore makes the same decisions.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.stats import norm

from experiments.bandit.policies import PolicySpec, caldec_policy_body
from experiments.bandit.trace import Trace, event_id
from models.bandit_data import BanditTask
from models.calibration import gaussian_pit
from models.callinucb import CalLinUCB
from models.refit import CalibrationLog, RefitNotPossible, refit_recalibrator
from models.split import in_calibration_set, tie_break_seed
from service.bandits.refit import refit_config
from service.bandits.schemas import PolicyCreate
from service.bandits.specs import new_model

Z90 = float(norm.ppf(0.95))


def resolved_params(spec: PolicySpec, task: BanditTask, name: str, seed: int) -> dict[str, Any]:
    body = caldec_policy_body(spec, name, task.arms, task.n_features, seed)
    return PolicyCreate(**body).resolved_params()


def run_caldec(
    task: BanditTask, spec: PolicySpec, seed: int, name: str, record_scores: bool = False
) -> Trace:
    algorithm = str(spec.params["algorithm"])
    params = resolved_params(spec, task, name, seed)
    model = new_model(algorithm, len(task.arms), task.n_features, params)
    calibrated = isinstance(model, CalLinUCB)
    prequential = params["calibration"] == "prequential"
    fraction = float(params["calibration_fraction"])
    every_n, window = int(params["refit_every_n"]), int(params["calibration_window"])
    config = refit_config(params)
    n, k = task.n_rounds, len(task.arms)
    chosen = np.empty(n, dtype=np.int64)
    chosen_mean, chosen_std = np.empty(n), np.empty(n)
    swaps: list[tuple[int, dict[str, Any]]] = []  # (first round, recalibrators in force)
    scores = (np.empty((n, k)), np.empty((n, k)), np.empty((n, k)), np.empty((n, k)))
    log: dict[str, list[Any]] = {
        "event": [],
        "arm": [],
        "x": [],
        "reward": [],
        "mean": [],
        "std": [],
    }
    n_calibration = mark = refits = 0
    z_low, z_high = np.full(k, -Z90), np.full(k, Z90)
    start = time.perf_counter()
    for t in range(n):
        x = task.contexts[t]
        event = event_id(name, t)
        arm, s = model.select(
            x, lambda e=event: np.random.default_rng(tie_break_seed(name, e, seed))
        )
        reward = float(task.rewards[t, arm])
        chosen[t] = arm
        chosen_mean[t], chosen_std[t] = s.mean[arm], s.std[arm]
        if record_scores:
            scores[0][t], scores[1][t], scores[2][t], scores[3][t] = s.mean, s.std, z_low, z_high
        held_out = in_calibration_set(name, event, fraction)
        if prequential or not held_out:
            model.update(arm, x, reward)
        if calibrated and (prequential or held_out):
            for key, value in (
                ("event", event),
                ("arm", arm),
                ("x", x),
                ("reward", reward),
                ("mean", s.mean[arm]),
                ("std", s.std[arm]),
            ):
                log[key].append(value)
            n_calibration += 1
            if n_calibration - mark >= every_n:
                mark = n_calibration
                try:
                    outcome = refit_recalibrator(
                        model, name, _calibration_log(model, log, window, prequential), config
                    )
                except RefitNotPossible:
                    continue
                if outcome.accepted:
                    model.set_recalibrators(outcome.recalibrators)
                    swaps.append((t + 1, outcome.recalibrators))
                    refits += 1
                    if record_scores:
                        z_low, z_high = model.interval_z(0.05), model.interval_z(0.95)
    seconds = time.perf_counter() - start
    rewards = task.rewards[np.arange(n), chosen]
    pit_raw = gaussian_pit(chosen_mean, chosen_std, rewards)
    trace = Trace(chosen=chosen, seconds=seconds, pit_raw=pit_raw, n_refits=refits)
    if isinstance(model, CalLinUCB):
        trace.pit_recal = _recalibrated(model, pit_raw, chosen, swaps)
    if record_scores:
        trace.scores_mean, trace.scores_std, trace.z_low, trace.z_high = scores
    return trace


def _recalibrated(
    model: CalLinUCB,
    pit: np.ndarray[Any, Any],
    arms: np.ndarray[Any, Any],
    swaps: list[tuple[int, dict[str, Any]]],
) -> np.ndarray[Any, Any]:
    """``R_t(p_t)`` with the recalibrators in force at each round (identity before the first)."""
    out = pit.copy()
    helper = CalLinUCB(model.config)
    for i, (first, recalibrators) in enumerate(swaps):
        last = swaps[i + 1][0] if i + 1 < len(swaps) else pit.size
        if first < last:
            helper.set_recalibrators(recalibrators)
            out[first:last] = helper.recalibrated_pit(arms[first:last], pit[first:last])
    return out


def _calibration_log(
    model: CalLinUCB, log: dict[str, list[Any]], window: int, prequential: bool
) -> CalibrationLog:
    """The newest ``window`` calibration points, with forecasts as the server computes them."""
    sl = slice(max(0, len(log["event"]) - window), None)
    arms = np.array(log["arm"][sl], dtype=np.int64)
    rewards = np.array(log["reward"][sl], dtype=np.float64)
    if prequential:
        mean = np.array(log["mean"][sl], dtype=np.float64)
        std = np.array(log["std"][sl], dtype=np.float64)
    else:
        mean, std = model.predict_rows(arms, np.array(log["x"][sl], dtype=np.float64))
    return CalibrationLog(list(log["event"][sl]), arms, mean, std, rewards)
