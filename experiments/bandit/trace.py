"""What one run of a policy on a task leaves behind, and the metrics computed from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.bandit_data import BanditTask
from models.calibration import calibration_error

FloatArray = NDArray[np.float64]


@dataclass
class Trace:
    """Per-round choices of one run. ``pit_*`` only for LinUCB-family policies; ``scores_*``
    (every arm's mean, std and 90% interval z-values) only when recorded."""

    chosen: NDArray[np.int64]
    seconds: float
    pit_raw: FloatArray | None = None
    pit_recal: FloatArray | None = None
    scores_mean: FloatArray | None = None
    scores_std: FloatArray | None = None
    z_low: FloatArray | None = None
    z_high: FloatArray | None = None
    n_refits: int = 0


def event_id(policy_name: str, t: int) -> str:
    """The event id of round ``t``, shared by the in-process run and the HTTP replay."""
    return f"{policy_name}:{t}"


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
