"""CalLinUCB over a hybrid linear model: arms described by features, scored from the
recalibrated forecast of one reward.

The forecast is the hybrid model's (``models.bandits.hybrid``) in CalLinUCB's predictive form
(``models.bandits.callinucb``): ``N(mu_a, f_a^2)`` with ``mu_a = z_a . beta + x . theta_a`` and
``f_a = sigma sqrt(1 + leverage)``, the leverage of the joint posterior, and ``sigma`` the one
residual noise of the joint fit (every arm shares it). Its recalibrators are fit, and its scores
made, exactly as CalLinUCB's on disjoint arms: a forecast whose rewards spread ``c`` times as
wide as it says gets a ``c`` times wider bound, and a calibrated one is hybrid LinUCB.

Algorithm 1's holdout refit (``without``) takes the held-out rows out of each arm's ``A_a`` and
``b_a`` and rebuilds the shared part from them: exactly the model that never learned them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.config import CalLinUCBConfig
from caldec.models.bandits.hybrid import HybridLinUCB

__all__ = ["HybridCalLinUCB"]


class HybridCalLinUCB(CalLinUCB, HybridLinUCB):
    """CalLinUCB's recalibrated scores over hybrid LinUCB's forecast.

    >>> config = CalLinUCBConfig(n_arms=2, n_features=1, n_arm_features=1)
    >>> policy = HybridCalLinUCB(config, arm_features=[[1.0], [-1.0]])
    >>> _ = policy.update(0, [1.0], 1.0)
    >>> bool(policy.score([1.0]).mean[1] < 0)  # arm 1's opposite features: the opposite guess
    True
    """

    config: CalLinUCBConfig

    def __init__(self, config: CalLinUCBConfig, arm_features: ArrayLike | None = None) -> None:
        super().__init__(config)  # CalLinUCB's, whose base is the hybrid regression
        if arm_features is not None:
            self.arm_features_ = self._all_features(arm_features)

    def _set_noise(self, arm: int) -> None:
        """Every arm's ``sigma``: one update moves the joint fit, and so the shared noise."""
        var = self.shared_noise_var() if self.config.estimate_noise else 1.0
        self.noise_var_ = np.full(self.config.n_arms, var)
        self._sigma = np.full(self.config.n_arms, math.sqrt(var))

    def restore(self, saved: dict[str, Any]) -> None:
        super().restore(saved)
        self._set_noise(0)

    def _solve_arm(self, arm: int) -> None:
        self._learning = True  # A0 is rebuilt from every arm once all rows are out
        try:
            self.refactor(arm)
        finally:
            self._learning = False

    def _rows_taken_out(self) -> None:
        self.rebuild_shared()
        self._set_noise(0)
