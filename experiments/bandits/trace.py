"""What one run of a policy on a task leaves behind, and the metrics computed from it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from caldec.models.calibration.metrics import calibration_error
from caldec.models.datasets.bandit_tasks import BanditTask
from caldec.models.types import FloatArray


@dataclass
class Trace:
    """Per-round choices of one run. ``pit_*`` (prequential PIT of each reward under the
    predictive forecast that chose its arm, raw and recalibrated) only for CalLinUCB;
    ``scores_*`` (every arm's mean, recalibrated expected reward, posterior std of the mean and
    effective z) only when recorded; ``z_trace`` the refit rounds and each arm's effective z
    after it."""

    chosen: NDArray[np.int64]
    seconds: float
    pit_raw: FloatArray | None = None
    pit_recal: FloatArray | None = None
    scores_mean: FloatArray | None = None
    scores_expected: FloatArray | None = None
    scores_std: FloatArray | None = None
    scores_z: FloatArray | None = None
    n_refits: int = 0
    reward_type: str | None = None
    z_trace: list[tuple[int, list[float]]] = field(default_factory=list)


def event_id(prefix: str, t: int) -> str:
    """The event id of round ``t``, shared by the in-process run and the HTTP replay."""
    return f"{prefix}:{t}"


def metrics(task: BanditTask, trace: Trace) -> dict[str, Any]:
    """Cumulative reward, regret against the oracle, optimal fraction, calibration, speed.

    Regret is in expectation: ``sum_t max_a E[r_t,a] - E[r_t,chosen]``. Calibration errors
    (eq. 2) are of the prequential PIT of each reward under the forecast that chose it (the
    model had not seen that reward), over the second half of the rounds.
    """
    n = task.n_rounds
    rows = np.arange(n)
    best = task.expected.max(axis=1)
    got = task.expected[rows, trace.chosen]
    regret = best - got
    out: dict[str, Any] = {
        "rounds": n,
        "cumulative_reward": float(task.rewards[rows, trace.chosen].sum()),
        "regret": float(regret.sum()),
        "optimal_fraction": float(np.mean(np.isclose(got, best))),
        "ms_per_1000_decisions": 1e6 * trace.seconds / max(n, 1),
        "seconds": trace.seconds,
        "n_refits": trace.n_refits,
    }
    if trace.reward_type is not None:
        out["reward_type"] = trace.reward_type
    if trace.z_trace:
        z_final = trace.z_trace[-1][1]
        out["effective_z_final"] = z_final
        out["effective_z_mean"] = float(np.mean(z_final))
    half = slice(n // 2, n)
    if trace.pit_raw is not None and n >= 4:
        out["calibration_error_raw"] = calibration_error(trace.pit_raw[half])
    if trace.pit_recal is not None and n >= 4:
        out["calibration_error_recalibrated"] = calibration_error(trace.pit_recal[half])
    return out


def regret_curve(task: BanditTask, trace: Trace, points: int = 100) -> list[float]:
    rows = np.arange(task.n_rounds)
    regret = np.cumsum(task.expected.max(axis=1) - task.expected[rows, trace.chosen])
    at = np.unique(np.linspace(0, task.n_rounds - 1, min(points, task.n_rounds)).astype(int))
    return [float(v) for v in regret[at]]
