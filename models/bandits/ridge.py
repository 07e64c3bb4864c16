"""The per-arm ridge regressions under LinUCB: their state, the rank-1 update, the checked
update path, checkpoints and persistence.

Per arm ``a``

    A_a = lambda * I + sum_t x_t x_t^T,    b_a = sum_t r_t x_t,    theta_a = A_a^-1 b_a

with ``A_a^-1`` kept by rank-1 Sherman-Morrison updates and recomputed from ``A_a`` by Cholesky
every ``refactor_every`` updates of that arm. ``LinUCB`` (``models.bandits.linucb``) adds the
scores, the selection and the input checks of an update on top of these arrays.
"""

from __future__ import annotations

import math
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.blas import dger

from caldec.models.bandits.config import LinUCBConfig
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

_ARM_ARRAYS = ("A_", "A_inv_", "b_", "theta_", "n_", "sum_r2_", "mass_", "since_refactor_")


def all_finite(x: FloatArray) -> bool:
    """Whether every entry is finite: one sum, since NaN and inf propagate through it (a sum
    that overflows is refused too: such contexts would overflow the scores anyway)."""
    return math.isfinite(float(x.sum()))


class RidgeArms:
    """``K`` ridge regressions of dimension ``d``, one per arm, updated one reward at a time."""

    def __init__(self, config: LinUCBConfig) -> None:
        self.config = config
        k, d = config.n_arms, config.n_features
        eye = np.eye(d)
        self.A_: FloatArray = np.broadcast_to(config.ridge * eye, (k, d, d)).copy()
        self.A_inv_: FloatArray = np.broadcast_to(eye / config.ridge, (k, d, d)).copy()
        self.b_: FloatArray = np.zeros((k, d))
        self.theta_: FloatArray = np.zeros((k, d))
        self.n_: NDArray[np.int64] = np.zeros(k, dtype=np.int64)
        self.sum_r2_: FloatArray = np.zeros(k)
        self.since_refactor_: NDArray[np.int64] = np.zeros(k, dtype=np.int64)
        self.mass_: FloatArray = np.zeros(k)  # sum of |x|^2 per arm (derived: trace A - d lambda)
        self._fast_ok = config.ridge >= 1e-50
        self._load: list[float] = [0.0] * k  # mass + sum r^2 per arm
        self._stale: set[int] = set()  # arms whose last refactor failed

    def _arm(self, arm: int) -> int:
        if not 0 <= int(arm) < self.config.n_arms:
            raise ModelInputError(f"arm must be in [0, {self.config.n_arms}), got {arm}")
        return int(arm)

    # ------------------------------------------------------------------ noise
    def noise_var(self) -> FloatArray:
        """Per-arm residual variance ``sigma_a^2 = (nu_0 + RSS_a) / (nu_0 + max(n_a - d, 0))``.

        ``RSS_a = sum r^2 - theta_a . b_a - lambda |theta_a|^2`` (since ``A_a theta_a = b_a``),
        shrunk to the prior variance 1 with ``nu_0 = noise_prior_weight`` pseudo-observations
        [ours: an arm without data has ``sigma = 1``, LinUCB's implicit noise scale].
        """
        rss = (
            self.sum_r2_
            - np.einsum("kd,kd->k", self.theta_, self.b_)
            - self.config.ridge * np.einsum("kd,kd->k", self.theta_, self.theta_)
        )
        nu0 = self.config.noise_prior_weight
        dof = np.maximum(self.n_ - self.config.n_features, 0)
        return np.asarray((nu0 + np.maximum(rss, 0.0)) / (nu0 + dof), dtype=np.float64)

    def arm_noise_var(self, arm: int) -> float:
        """``noise_var`` of one arm in O(d): ``theta . b + lambda |theta|^2`` is one dot
        product, ``theta . (b + lambda theta)`` (the per-reward update of CalLinUCB)."""
        config = self.config
        theta = self.theta_[arm]
        rss = float(self.sum_r2_[arm]) - float(theta @ (self.b_[arm] + config.ridge * theta))
        nu0 = config.noise_prior_weight
        dof = max(int(self.n_[arm]) - config.n_features, 0)
        return (nu0 + max(rss, 0.0)) / (nu0 + dof)

    def noise_std(self) -> FloatArray:
        """Per-arm residual standard deviation ``sigma_hat`` (ones unless ``estimate_noise``)."""
        if not self.config.estimate_noise:
            return np.ones(self.config.n_arms)
        return np.sqrt(self.noise_var())

    # --------------------------------------------------------------- learning
    def _learn(
        self, a: int, x: FloatArray, r: float, a_inv_x: FloatArray, denom: float, s: float
    ) -> None:
        """The update proper: in-place rank-1 BLAS updates (dger) on the transposed,
        Fortran-ordered views, then a Cholesky refactor every ``refactor_every`` updates."""
        a_inv = self.A_inv_[a]
        dger(-1.0 / denom, a_inv_x, a_inv_x, a=a_inv.T, overwrite_a=1)
        dger(1.0, x, x, a=self.A_[a].T, overwrite_a=1)
        b = self.b_[a]
        b += r * x
        self.n_[a] += 1
        self.sum_r2_[a] += r * r
        self.mass_[a] += s  # s = |x|^2
        self._load[a] += s + r * r
        self.since_refactor_[a] += 1
        if self.since_refactor_[a] >= self.config.refactor_every:
            self._try_refactor(a)
        self.theta_[a] = a_inv @ b

    def _learn_checked(
        self, a: int, x: FloatArray, r: float, a_inv_x: FloatArray, denom: float
    ) -> None:
        """``_learn`` for magnitudes near the float range: applied to the arm, checked, and
        taken back (``ModelInputError``, state unchanged) if any quantity the model keeps or
        derives would stop being finite. Data of ordinary scale never comes here."""
        saved = self.checkpoint([a])
        try:
            if math.isfinite(denom) and denom > 0.0:
                self._learn(a, x, r, a_inv_x, denom, float(x @ x))
            else:  # the running inverse is no use: rebuild it from A after the update
                dger(1.0, x, x, a=self.A_[a].T, overwrite_a=1)
                self.b_[a] += r * x
                self.n_[a] += 1
                self.sum_r2_[a] += r * r
                self.mass_[a] += float(x @ x)
                self._load[a] = float(self.mass_[a] + self.sum_r2_[a])
                self.refactor(a)
                self.theta_[a] = self.A_inv_[a] @ self.b_[a]
            ok = self._arm_finite(a)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            ok = False
        if not ok:
            self.restore(saved)
            raise ModelInputError(
                "learning this reward would overflow the model (context or reward too large "
                "for the policy's accumulated state); nothing was learned"
            )

    def _arm_finite(self, a: int) -> bool:
        """Whether every quantity of arm ``a`` is finite (``A``, ``A^-1``, ``b``, ``theta``,
        the mass and the residual noise)."""
        return (
            bool(np.isfinite(self.A_[a]).all() and np.isfinite(self.A_inv_[a]).all())
            and all_finite(self.b_[a])
            and all_finite(self.theta_[a])
            and math.isfinite(float(self.sum_r2_[a]) + float(self.mass_[a]))
            and math.isfinite(self.arm_noise_var(a))
        )

    def _try_refactor(self, a: int) -> None:
        """``refactor``, keeping the running inverse when ``A`` is numerically singular (the
        next update tries again)."""
        try:
            self.refactor(a)
            self._stale.discard(a)
        except np.linalg.LinAlgError:
            self._stale.add(a)

    def refactor(self, arm: int) -> None:
        """Recompute ``A_a^-1`` exactly from ``A_a`` by Cholesky factorisation."""
        a = self._arm(arm)
        factor = cho_factor(self.A_[a], lower=True)
        self.A_inv_[a] = cho_solve(factor, np.eye(self.config.n_features))
        self.since_refactor_[a] = 0

    # ------------------------------------------------------------ checkpoints
    def checkpoint(self, arms: ArrayLike) -> dict[str, Any]:
        """A copy of the state of ``arms``, for ``restore`` (a batch learned all or nothing)."""
        idx = np.unique(np.asarray(arms, dtype=np.int64))
        return {
            "arms": idx,
            **{name: getattr(self, name)[idx].copy() for name in _ARM_ARRAYS},
        }

    def restore(self, saved: dict[str, Any]) -> None:
        """Put back the arms' state that ``checkpoint`` copied."""
        idx = saved["arms"]
        for name in _ARM_ARRAYS:
            getattr(self, name)[idx] = saved[name]
        self._derive_bookkeeping()

    def _derive_bookkeeping(self) -> None:
        """The plain-float copies the hot path reads, from the arrays."""
        self._load = [float(v) for v in self.mass_ + self.sum_r2_]
        due = self.since_refactor_ >= self.config.refactor_every
        self._stale = {int(a) for a in np.flatnonzero(due)}

    # ------------------------------------------------------------ persistence
    def to_state(self) -> dict[str, Any]:
        """Return the learned state as a dict of arrays and scalars."""
        return self.regression_state()

    def regression_state(self) -> dict[str, Any]:
        """The per-arm ridge regressions' state (all of LinUCB's state)."""
        return {
            "A": self.A_.copy(),
            "A_inv": self.A_inv_.copy(),
            "b": self.b_.copy(),
            "theta": self.theta_.copy(),
            "n": self.n_.copy(),
            "sum_r2": self.sum_r2_.copy(),
            "since_refactor": self.since_refactor_.copy(),
        }

    def load_state(self, state: dict[str, Any]) -> Self:
        """Restore what ``to_state`` returned; returns ``self``."""
        k, d = self.config.n_arms, self.config.n_features
        a = np.asarray(state["A"], dtype=np.float64)
        if a.shape != (k, d, d):
            raise ModelInputError(f"state is for shape {a.shape}, policy has ({k}, {d}, {d})")
        self.A_ = a.copy()
        self.A_inv_ = np.asarray(state["A_inv"], dtype=np.float64).copy()
        self.b_ = np.asarray(state["b"], dtype=np.float64).copy()
        self.n_ = np.asarray(state["n"], dtype=np.int64).copy()
        self.sum_r2_ = np.asarray(state["sum_r2"], dtype=np.float64).copy()
        self.since_refactor_ = np.asarray(state["since_refactor"], dtype=np.int64).copy()
        self.theta_ = np.asarray(state["theta"], dtype=np.float64).copy()
        self.mass_ = np.trace(self.A_, axis1=1, axis2=2) - d * self.config.ridge
        self._derive_bookkeeping()
        return self

    @classmethod
    def from_state(cls, config: LinUCBConfig, state: dict[str, Any]) -> Self:
        """Build a policy from ``config`` and a ``to_state`` dict."""
        return cls(config).load_state(state)
