"""The calibration points a policy has logged so far, as the server's decision log keeps them:
the in-process runner and the offline replay of a candidate (``models.bandits.offline``) read a
refit's window from it exactly as ``service/bandits/refit.py`` reads it from the database."""

from __future__ import annotations

from typing import Any

import numpy as np

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.refit import CalibrationLog, RefitNotPossible, RefitOutcome
from caldec.models.bandits.serving import ServedPolicy


class CalibrationWindow:
    """The calibration points logged so far (what the server keeps in its decision log)."""

    def __init__(self, keep: int | None = None) -> None:
        self.keep = keep  # [ours] at least the newest ``keep`` points are kept (None: all)
        self.event: list[str] = []
        self.arm: list[int] = []
        self.x: list[Any] = []
        self.reward: list[float] = []
        self.mean: list[float] = []
        self.fstd: list[float] = []

    def add(self, event: str, arm: int, x: Any, reward: float, mean: float, fstd: float) -> None:
        self.event.append(event)
        self.arm.append(arm)
        self.x.append(x)
        self.reward.append(reward)
        self.mean.append(mean)
        self.fstd.append(fstd)
        if self.keep is not None and len(self.event) > 2 * self.keep:  # amortized trimming
            for points in (self.event, self.arm, self.x, self.reward, self.mean, self.fstd):
                del points[: len(points) - self.keep]

    def log(self, policy: ServedPolicy) -> CalibrationLog:
        """The newest ``calibration_window`` points, as the server's refit reads them."""
        start = max(0, len(self.event) - policy.serving.calibration_window)
        sl = slice(start, None)
        arms = np.array(self.arm[sl], dtype=np.int64)
        rewards = np.array(self.reward[sl], dtype=np.float64)
        model = policy.model
        if not isinstance(model, CalLinUCB):
            raise TypeError("only a CalLinUCB policy has a calibration log")
        forecasts = contexts = None
        if policy.serving.prequential:
            mean = np.array(self.mean[sl], dtype=np.float64)
            fstd = np.array(self.fstd[sl], dtype=np.float64)
            forecasts = (mean, fstd)
        else:
            contexts = np.array(self.x[sl], dtype=np.float64)
        return policy.calibration_log(
            model,
            self.event[sl],
            arms,
            rewards,
            forecasts=forecasts,
            contexts=contexts,
            n_calibration=policy.n_calibration,
        )


def refit_when_due(policy: ServedPolicy, window: CalibrationWindow) -> RefitOutcome | None:
    """At every ``refit_every_n``-th calibration reward, as the server's inline mode: fit a
    candidate on the window's log and swap it in when accepted; the accepted outcome, or
    ``None`` (not due, not possible yet, or rejected)."""
    model = policy.model
    if not isinstance(model, CalLinUCB) or not policy.refit_count_reached():
        return None
    policy.refit_mark = policy.n_calibration
    try:
        outcome = policy.fit_candidate(model, window.log(policy))
    except RefitNotPossible:
        return None
    if not outcome.accepted:
        return None
    policy.adopt(outcome)
    return outcome
