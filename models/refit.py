"""One refit of a CalLinUCB recalibrator on held-out data (Algorithm 1, step 4), as a pure
function shared by the server's refit job and the in-process benchmark.

The calibration points are split by hash into a fit part and an evaluation part
(``models.split.in_evaluation_part``). The candidate is fit on the first; the calibration error
(eq. 2) of the raw forecasts, of the serving recalibrator and of the candidate are measured on
the second. [ours] The candidate is accepted unless it is worse on the evaluation part than the
serving recalibrator by more than ``accept_tolerance``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.calibration import calibration_error, gaussian_pit, reliability_curve, sharpness
from models.callinucb import CalLinUCB
from models.errors import ModelError
from models.linucb import FloatArray
from models.recalibration import Recalibrator
from models.split import in_evaluation_part


class RefitNotPossible(ModelError):
    """Too few calibration points, or none on one side of the fit/evaluation split."""


@dataclass(frozen=True)
class RefitConfig:
    eval_fraction: float = 0.25
    accept_tolerance: float = 0.005  # in units of eq. 2 with 20 thresholds
    n_thresholds: int = 20
    min_points: int = 4


@dataclass(frozen=True)
class CalibrationLog:
    """Calibration points: each event's arm, its Gaussian forecast and the observed reward."""

    event_ids: list[str]
    arms: NDArray[np.int64]
    mean: FloatArray
    std: FloatArray
    rewards: FloatArray


@dataclass(frozen=True)
class RefitOutcome:
    accepted: bool
    recalibrators: dict[str, Recalibrator]
    metrics: dict[str, Any]


def _error(model: CalLinUCB, arms: NDArray[np.int64], pit: FloatArray, m: int) -> float:
    return calibration_error(model.recalibrated_pit(arms, pit), m)


def refit_recalibrator(
    model: CalLinUCB, policy: str, log: CalibrationLog, config: RefitConfig
) -> RefitOutcome:
    """Fit a candidate recalibrator for ``model`` on ``log``; ``model`` itself is not changed.

    Raises ``RefitNotPossible`` when the log is too small to fit and evaluate.
    """
    n = len(log.event_ids)
    if n < config.min_points:
        raise RefitNotPossible(f"only {n} calibration rewards logged; need {config.min_points}")
    pit = gaussian_pit(log.mean, log.std, log.rewards)
    is_eval = np.array(
        [in_evaluation_part(policy, e, config.eval_fraction) for e in log.event_ids], dtype=bool
    )
    if is_eval.all() or not is_eval.any():
        raise RefitNotPossible("the calibration rewards do not yet cover both fit and eval parts")
    candidate = CalLinUCB.from_state(model.config, model.regression_state())
    candidate.fit_recalibration(log.arms[~is_eval], pit[~is_eval])
    eval_arms, eval_pit = log.arms[is_eval], pit[is_eval]
    m = config.n_thresholds
    raw = calibration_error(eval_pit, m)
    serving = _error(model, eval_arms, eval_pit, m)
    after = _error(candidate, eval_arms, eval_pit, m)
    accepted = after <= serving + config.accept_tolerance
    _, curve = reliability_curve(candidate.recalibrated_pit(eval_arms, eval_pit), m)
    metrics: dict[str, Any] = {
        "n_fit": int((~is_eval).sum()),
        "n_eval": int(is_eval.sum()),
        "calibration_error_raw": raw,
        "calibration_error_serving": serving,
        "calibration_error_candidate": after,
        "calibration_error_before": serving,
        "calibration_error_after": after if accepted else serving,
        "reliability_after": [float(v) for v in curve],
        "sharpness": sharpness(log.std[is_eval]),
        "exploration_z": [float(z) for z in candidate.exploration_z(np.zeros(1), np.zeros(1))],
        "accepted": bool(accepted),
    }
    return RefitOutcome(bool(accepted), candidate.recalibrators_, metrics)
