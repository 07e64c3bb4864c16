"""One refit of a CalLinUCB recalibrator (Algorithm 1, steps 2-4), as pure functions shared by
the server's refit job and the in-process benchmark.

Calibration points are forecasts of rewards the model had not learned when it made them:

* ``prequential`` (the default): the forecast logged with each decision, made before the
  policy learned that decision's reward; every reward trains the policy *and* calibrates it.
* ``holdout`` (Algorithm 1): each refit draws a fresh random part ``D_cal`` of the logged
  window (``hash("cal", salt, event) < fraction`` with a new salt per refit), takes it back out
  of a copy of the regression (``CalLinUCB.without``), and forecasts it with that copy. The
  serving regression keeps learning from every reward, so no event is withheld for ever [ours:
  Algorithm 1 acts with the model trained on ``D_train``; we act with the one trained on all of
  it, which is at least as good, and calibrate it with the cross-fitted forecasts].

The calibration points are split by hash into a fit part and an evaluation part
(``models.calibration.split.in_evaluation_part``). The candidate is fit on the first; the
calibration error of the raw forecasts, of the serving recalibrator and of the candidate are
measured on the second: eq. 2 of the PIT values for continuous rewards, the reliability term
of the Brier score for 0/1 rewards. [ours] The candidate is accepted unless it is worse on the
evaluation part than the serving recalibrator by more than the tolerance
(``models.calibration.acceptance``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.calibration.acceptance import accept
from caldec.models.calibration.metrics import (
    binned_reliability,
    brier_reliability,
    calibration_error,
    gaussian_pit,
    reliability_curve,
    sharpness,
)
from caldec.models.calibration.probability import ProbabilityCalibrator
from caldec.models.calibration.recalibrators import Recalibrator
from caldec.models.calibration.split import in_evaluation_part
from caldec.models.errors import ModelError, ModelInputError
from caldec.models.events import hash_fraction
from caldec.models.types import FloatArray


class RefitNotPossible(ModelError):
    """Too few calibration points, none on one side of the fit/evaluation split, or a reward
    type that ``auto`` has not decided yet."""


Mask = NDArray[np.bool_]  # one flag per calibration point


@dataclass(frozen=True)
class RefitConfig:
    eval_fraction: float = 0.25
    accept_tolerance: float = 0.005  # eq. 2 with 20 thresholds (continuous rewards)
    accept_tolerance_binary: float = 0.001  # Brier reliability (0/1 rewards)
    n_thresholds: int = 20
    n_bins: int = 10
    min_points: int = 4


@dataclass(frozen=True)
class CalibrationLog:
    """Calibration points: each event's arm, the predictive forecast ``N(mean, forecast_std^2)``
    of its reward made before the reward was learned (``clip(mean)`` for 0/1 rewards), and the
    observed reward."""

    event_ids: list[str]
    arms: NDArray[np.int64]
    mean: FloatArray
    forecast_std: FloatArray
    rewards: FloatArray


@dataclass(frozen=True)
class RefitOutcome:
    accepted: bool
    recalibrators: dict[str, Recalibrator]
    calibrators: dict[str, ProbabilityCalibrator]
    metrics: dict[str, Any]


def holdout_log(
    model: CalLinUCB,
    event_ids: Sequence[str],
    arms: NDArray[np.int64],
    contexts: FloatArray,
    rewards: FloatArray,
    fraction: float,
    salt: str,
) -> CalibrationLog:
    """Algorithm 1's ``D_cal`` for one refit: a fresh ``fraction`` of the logged (and learned)
    rows, forecast by the regression refit without them."""
    chosen = np.array([hash_fraction("cal", salt, e) < fraction for e in event_ids], dtype=bool)
    if not chosen.any():
        raise RefitNotPossible("the holdout part of the calibration window is empty")
    cal_arms, cal_x, cal_r = arms[chosen], contexts[chosen], rewards[chosen]
    try:
        mean, fstd = model.without(cal_arms, cal_x, cal_r).forecast_rows(cal_arms, cal_x)
    except (ModelInputError, np.linalg.LinAlgError) as exc:
        raise RefitNotPossible(f"D_cal cannot be taken out of the regression: {exc}") from exc
    ids = [e for e, keep in zip(event_ids, chosen, strict=True) if keep]
    return CalibrationLog(ids, cal_arms, mean, fstd, cal_r)


def refit_recalibrator(
    model: CalLinUCB, split_key: str, log: CalibrationLog, config: RefitConfig
) -> RefitOutcome:
    """Fit a candidate recalibrator for ``model`` on ``log``; ``model`` itself is not changed.

    Raises ``RefitNotPossible`` when the log is too small to fit and evaluate.
    """
    kind = model.reward_type()
    if kind is None:
        raise RefitNotPossible(
            f"reward type not decided yet: 'auto' waits for {model.config.auto_binary_after} "
            "rewards"
        )
    n = len(log.event_ids)
    if n < config.min_points:
        raise RefitNotPossible(
            f"only {n} calibration reward{'' if n == 1 else 's'} logged; a refit needs at least "
            f"{config.min_points}, "
            f"and a recalibrator serves an arm once it was fit on "
            f"{model.config.min_calibration_points} (min_calibration_points)"
        )
    is_eval = np.array(
        [in_evaluation_part(split_key, e, config.eval_fraction) for e in log.event_ids],
        dtype=bool,
    )
    if is_eval.all() or not is_eval.any():
        raise RefitNotPossible("the calibration rewards do not yet cover both fit and eval parts")
    candidate = CalLinUCB(model.config)
    candidate.n_nonbinary_ = model.n_nonbinary_
    try:
        if kind == "binary":
            metrics = _binary(model, candidate, log, is_eval, config)
            tolerance = config.accept_tolerance_binary
        else:
            metrics = _continuous(model, candidate, log, is_eval, config)
            tolerance = config.accept_tolerance
    except (ModelInputError, np.linalg.LinAlgError) as exc:  # e.g. a non-0/1 reward in binary
        raise RefitNotPossible(f"the calibration points cannot be fit: {exc}") from exc
    accepted = accept(
        metrics["calibration_error_candidate"], metrics["calibration_error_serving"], tolerance
    )
    metrics.update(
        {
            "reward_type": kind,
            "n_fit": int((~is_eval).sum()),
            "n_eval": int(is_eval.sum()),
            # the summary pair every refit answers with (the inventory refit's too): before is
            # the serving recalibrator's held-out error, after the one serving from now on
            "calibration_error_before": metrics["calibration_error_serving"],
            "calibration_error_after": metrics[
                "calibration_error_candidate" if accepted else "calibration_error_serving"
            ],
            "sharpness": _sharpness(kind, log, is_eval),
            "accepted": bool(accepted),
        }
    )
    return RefitOutcome(bool(accepted), candidate.recalibrators_, candidate.calibrators_, metrics)


def _sharpness(kind: str, log: CalibrationLog, ev: Mask) -> float:
    """Mean predictive variance of the evaluation points' forecasts (Bernoulli for 0/1)."""
    if kind == "binary":
        p = np.clip(log.mean[ev], 0.0, 1.0)
        return float(np.mean(p * (1.0 - p)))
    return sharpness(log.forecast_std[ev])


def _continuous(
    model: CalLinUCB, candidate: CalLinUCB, log: CalibrationLog, ev: Mask, config: RefitConfig
) -> dict[str, Any]:
    """Fits ``candidate``'s recalibrators on the fit part (not ``ev``); both models' metrics
    on the evaluation part (``ev``)."""
    fit = ~ev
    pit = gaussian_pit(log.mean, log.forecast_std, log.rewards)
    candidate.fit_recalibration(log.arms[fit], pit[fit])
    arms, p, m = log.arms[ev], pit[ev], config.n_thresholds
    serving, fitted = model.recalibrated_pit(arms, p), candidate.recalibrated_pit(arms, p)
    levels = reliability_curve(p, m)[0]
    return {
        "calibration_metric": "eq2",
        "calibration_error_raw": calibration_error(p, m),
        "calibration_error_serving": calibration_error(serving, m),
        "calibration_error_candidate": calibration_error(fitted, m),
        "exploration_z": [float(z) for z in candidate.exploration_z()],
        # the held-out points' reliability diagram (what the dashboard draws): the observed
        # share of PIT values at or below each expected level
        "reliability": {
            "expected": _rounded(levels),
            "raw": _rounded(reliability_curve(p, m)[1]),
            "serving": _rounded(reliability_curve(serving, m)[1]),
            "candidate": _rounded(reliability_curve(fitted, m)[1]),
        },
    }


def _rounded(values: NDArray[np.float64]) -> list[float]:
    return [round(float(v), 4) for v in values]


def _binned(prob: NDArray[np.float64], y: NDArray[np.float64], bins: int) -> dict[str, list[float]]:
    mean, freq, count = binned_reliability(np.clip(prob, 0.0, 1.0), y, bins)
    return {"forecast": _rounded(mean), "observed": _rounded(freq), "count": _rounded(count)}


def _binary(
    model: CalLinUCB, candidate: CalLinUCB, log: CalibrationLog, ev: Mask, config: RefitConfig
) -> dict[str, Any]:
    """Fits ``candidate``'s recalibrators on the fit part (not ``ev``); both models' metrics
    on the evaluation part (``ev``)."""
    fit = ~ev
    prob = np.clip(log.mean, 0.0, 1.0)
    candidate.fit_binary_calibration(log.arms[fit], prob[fit], log.rewards[fit])
    if not candidate.calibrators_:
        raise RefitNotPossible("the calibration rewards have only one outcome so far")
    arms, p, y, b = log.arms[ev], prob[ev], log.rewards[ev], config.n_bins
    step = 0.02
    up = candidate.calibrated_probability(arms, np.clip(p + step, 0.0, 1.0))
    down = candidate.calibrated_probability(arms, np.clip(p - step, 0.0, 1.0))
    width = np.clip(p + step, 0.0, 1.0) - np.clip(p - step, 0.0, 1.0)
    slope = (up - down) / np.maximum(width, 1e-12)
    alpha = model.config.alpha
    z = [
        float(alpha * np.median(slope[arms == a])) if np.any(arms == a) else alpha
        for a in range(model.config.n_arms)
    ]
    return {
        "calibration_metric": "brier_reliability",
        "calibration_error_raw": brier_reliability(p, y, b),
        "calibration_error_serving": brier_reliability(model.calibrated_probability(arms, p), y, b),
        "calibration_error_candidate": brier_reliability(
            candidate.calibrated_probability(arms, p), y, b
        ),
        "exploration_z": z,
        # per probability bin of the held-out points: mean forecast against observed frequency
        "reliability": {
            "raw": _binned(p, y, b),
            "serving": _binned(model.calibrated_probability(arms, p), y, b),
            "candidate": _binned(candidate.calibrated_probability(arms, p), y, b),
        },
    }
