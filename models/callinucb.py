"""CalLinUCB: LinUCB whose upper bound is the *recalibrated* quantile (NOTES section 3).

LinUCB scores arm ``a`` by the ``q = Phi(alpha)`` quantile of ``N(mu_a, s_a^2)``. CalLinUCB
replaces it by the ``q``-quantile of the recalibrated forecaster ``R o F_a``:

    F_a^-1(R^-1(q)) = mu_a + s_a * Phi^-1(R^-1(q))

where ``R`` is fit on PIT values ``F_a(r)`` of rewards the regression did not train on
(Algorithm 1). [ours: the paper gives no formula; this is the most faithful reading.]
Until ``R`` has seen ``min_calibration_points`` PIT values the policy is exactly LinUCB.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import norm

from models.calibration import gaussian_pit
from models.errors import ModelInputError
from models.linucb import FloatArray, LinUCB, LinUCBConfig
from models.recalibration import (
    Recalibrator,
    RecalibratorKind,
    make_recalibrator,
    recalibrator_from_state,
)
from models.validation import as_finite_array

GLOBAL = "global"


@dataclass(frozen=True)
class CalLinUCBConfig(LinUCBConfig):
    """LinUCB parameters plus the recalibration ones.

    Parameters
    ----------
    recalibrator
        ``"isotonic"`` (the paper's method) or ``"sigmoid"`` (the authors' code).
    per_arm
        One recalibrator per arm instead of one shared by all arms [ours: an option; a shared
        ``R`` rescales every arm's bonus by the same factor, like re-tuning ``alpha``].
    min_calibration_points
        Below this many PIT values a recalibrator is not used and the arm is scored as LinUCB.
    quantile_clip
        ``R^-1(q)`` is clipped to ``[clip, 1 - clip]`` before ``Phi^-1`` so the bound stays
        finite [ours].
    seed
        Seed of the sigmoid recalibrator's minibatch order.
    """

    recalibrator: RecalibratorKind = "isotonic"
    per_arm: bool = False
    min_calibration_points: int = 30
    quantile_clip: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.recalibrator not in ("isotonic", "sigmoid"):
            raise ModelInputError("recalibrator must be 'isotonic' or 'sigmoid'")
        if self.min_calibration_points < 2:
            raise ModelInputError("min_calibration_points must be at least 2")
        if not 0 < self.quantile_clip < 0.5:
            raise ModelInputError("quantile_clip must be in (0, 0.5)")


class CalLinUCB(LinUCB):
    """LinUCB scored with recalibrated quantiles.

    >>> policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=1, alpha=1.0))
    >>> overconfident = np.r_[np.linspace(0.0, 0.05, 25), np.linspace(0.95, 1.0, 25)]
    >>> _ = policy.fit_recalibration([0] * 50, overconfident)
    >>> bool(policy.exploration_z(np.zeros(2), np.ones(2))[0] > 1.0)  # widened bound
    True
    """

    config: CalLinUCBConfig

    def __init__(self, config: CalLinUCBConfig) -> None:
        super().__init__(config)
        self.recalibrators_: dict[str, Recalibrator] = {}
        self._z_cache: FloatArray | None = None

    @property
    def target_level(self) -> float:
        """The quantile level ``q = Phi(alpha)`` that LinUCB's bound sits at."""
        return float(norm.cdf(self.config.alpha))

    def _recalibrator_for(self, arm: int) -> Recalibrator | None:
        key = str(arm) if self.config.per_arm else GLOBAL
        recal = self.recalibrators_.get(key)
        if recal is None or recal.n_points_ < self.config.min_calibration_points:
            return None
        return recal

    def is_recalibrated(self) -> bool:
        """Whether any arm is scored with a recalibrated quantile."""
        return any(self._recalibrator_for(a) is not None for a in range(self.config.n_arms))

    def _z(self) -> FloatArray:
        """``Phi^-1(R^-1(q))`` per arm, or ``alpha`` where no recalibrator is ready.

        It depends only on the recalibrators, so it is computed once per swap and cached.
        """
        if self._z_cache is None:
            z = np.full(self.config.n_arms, self.config.alpha)
            clip = self.config.quantile_clip
            level = np.array([self.target_level])
            for arm in range(self.config.n_arms):
                recal = self._recalibrator_for(arm)
                if recal is not None:
                    inv = float(np.clip(recal.inverse(level)[0], clip, 1.0 - clip))
                    z[arm] = float(norm.ppf(inv))
            self._z_cache = z
        return self._z_cache

    def exploration_z(self, mean: FloatArray, std: FloatArray) -> FloatArray:
        """``Phi^-1(R^-1(q))`` per arm, or ``alpha`` where no recalibrator is ready."""
        return self._z().copy()

    def interval_z(self, level: float) -> FloatArray:
        """Per-arm ``Phi^-1(R^-1(level))``: the recalibrated ``level``-quantile of each arm is
        ``mean + z * std`` (the Gaussian's ``Phi^-1(level)`` where no recalibrator is ready)."""
        if not 0.0 < level < 1.0:
            raise ModelInputError("level must lie in (0, 1)")
        clip = self.config.quantile_clip
        z = np.full(self.config.n_arms, float(norm.ppf(level)))
        for arm in range(self.config.n_arms):
            recal = self._recalibrator_for(arm)
            if recal is not None:
                inv = float(np.clip(recal.inverse(np.array([level]))[0], clip, 1.0 - clip))
                z[arm] = float(norm.ppf(inv))
        return z

    def pit(self, arms: ArrayLike, contexts: ArrayLike, rewards: ArrayLike) -> FloatArray:
        """PIT values ``F_a(r)`` of observed rewards under the current regression."""
        r = as_finite_array(rewards, "rewards", ndim=1)
        mean, std = self.predict_rows(arms, contexts)
        if r.shape != mean.shape:
            raise ModelInputError("arms, contexts and rewards must have the same length")
        return gaussian_pit(mean, std, r)

    def fit_recalibration(self, arms: ArrayLike, pit: ArrayLike) -> CalLinUCB:
        """Fit the recalibrator(s) on held-out PIT values of the given arms; returns ``self``.

        With ``per_arm``, arms with fewer than 2 values keep no recalibrator.
        """
        arm_idx = np.asarray(arms, dtype=np.int64)
        p = as_finite_array(pit, "pit", ndim=1)
        if arm_idx.shape != p.shape:
            raise ModelInputError("arms and pit must have the same length")
        fitted: dict[str, Recalibrator] = {}
        if self.config.per_arm:
            for arm in np.unique(arm_idx):
                rows = p[arm_idx == arm]
                if rows.size >= 2:
                    recal = make_recalibrator(self.config.recalibrator, self.config.seed)
                    fitted[str(int(arm))] = recal.fit(rows)
        elif p.size >= 2:
            recal = make_recalibrator(self.config.recalibrator, self.config.seed)
            fitted[GLOBAL] = recal.fit(p)
        self.recalibrators_ = fitted
        self._z_cache = None
        return self

    def recalibrated_pit(self, arms: ArrayLike, pit: ArrayLike) -> FloatArray:
        """``R(p)`` for each PIT value, with the recalibrator each arm is scored with."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        p = as_finite_array(pit, "pit", ndim=1)
        out = p.copy()
        for arm in np.unique(arm_idx):
            recal = self._recalibrator_for(int(arm))
            if recal is not None:
                rows = arm_idx == arm
                out[rows] = recal.transform(p[rows])
        return out

    def set_recalibrators(self, recalibrators: dict[str, Recalibrator]) -> CalLinUCB:
        """Swap in already fitted recalibrators; returns ``self``."""
        self.recalibrators_ = dict(recalibrators)
        self._z_cache = None
        return self

    def recalibrator_state(self) -> dict[str, Any]:
        """The recalibrators' states, keyed ``"global"`` or by arm index."""
        return {key: recal.to_state() for key, recal in self.recalibrators_.items()}

    def load_recalibrator_state(self, state: dict[str, Any]) -> CalLinUCB:
        """Restore what ``recalibrator_state`` returned; returns ``self``."""
        self.recalibrators_ = {key: recalibrator_from_state(s) for key, s in state.items()}
        self._z_cache = None
        return self

    def to_state(self) -> dict[str, Any]:
        state = super().to_state()
        state["recalibrators"] = self.recalibrator_state()
        return state

    def load_state(self, state: dict[str, Any]) -> Self:
        super().load_state(state)
        self.load_recalibrator_state(dict(state.get("recalibrators", {})))
        return self
