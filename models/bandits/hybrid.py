"""LinUCB with hybrid linear models (Li et al., 2010, Algorithm 2): arms described by features.

Arm ``a`` has features ``w_a`` (``m`` numbers, ``config.n_arm_features``). Its expected reward at
context ``x`` (``d`` numbers) is a shared part over the context crossed with the arm's features
plus the arm's own part,

    E[r | x, a] = z_a . beta + x . theta_a,    z_a = vec(x w_a^T)  (d * m numbers),

so what one arm teaches ``beta`` scores every arm with similar features, and a new arm is scored
from its features before its first reward. ``beta`` and every ``theta_a`` are the joint ridge
regression (``ridge`` on each block), kept by Algorithm 2's block elimination:

    A0 = ridge I + sum z z^T - sum_a B_a^T A_a^-1 B_a,   b0 = sum r z - sum_a B_a^T A_a^-1 b_a,
    A_a = ridge I + sum x x^T,   B_a = sum x z^T,   b_a = sum r x   (over arm a's rewards),
    beta = A0^-1 b0,   theta_a = A_a^-1 (b_a - B_a beta),

and the leverage of a forecast, ``[z; x]``'s quadratic form in the joint posterior's inverse,
is ``(z - v)^T A0^-1 (z - v) + x^T u`` with ``u = A_a^-1 x`` and ``v = B_a^T u`` (Li et al.'s
``s_{t,a}``, regrouped). Scores, selection, Thompson draws and every rule built on them are
disjoint LinUCB's (``models.bandits.linucb``), read from this mean and leverage; the per-arm
``A_a``, ``A_a^-1`` and ``b_a`` are ``RidgeArms``' own arrays, kept as there (Sherman-Morrison,
a Cholesky refactor every ``refactor_every`` updates of an arm). ``CalLinUCB`` over this model
is ``models.bandits.hybrid_callinucb``.

[ours] With ``estimate_noise`` one residual noise serves every arm (the rewards share one
model): ``sigma^2 = (nu_0 + RSS) / (nu_0 + max(n - d m - sum_a min(n_a, d), 0))`` with the
joint fit's residual sum of squares. ``A0``'s Cholesky factor, ``beta`` and every ``theta_a``
are recomputed after each update (``A0`` is ``d m`` square: 200 for d = 20, m = 10), so no
rounding accumulates in them; a decision costs one triangular solve of the ``(K, d m)`` rows
against that factor. Arm features may change (``set_arm_features``): later decisions and
rewards use the new ones, the evidence already learned stays as it was learned.
"""

from __future__ import annotations

import math
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy import linalg
from scipy.linalg import lapack

from caldec.models.bandits.config import LinUCBConfig
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.ridge import RidgeArms, all_finite
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

__all__ = ["MAX_MAGNITUDE", "HybridLinUCB"]

# [ours] contexts, arm features and rewards of larger magnitude are refused: their products
# (z = x w^T, z z^T, r z) must stay far inside the float range
MAX_MAGNITUDE = 1e100


def _factor(a: FloatArray) -> FloatArray:
    """The lower Cholesky factor of a symmetric positive definite matrix (LAPACK's potrf)."""
    factor, info = lapack.dpotrf(a, lower=True, clean=True)
    if info != 0:
        raise np.linalg.LinAlgError("the matrix is not positive definite")
    return np.asarray(factor)


class HybridLinUCB(LinUCB):
    """Hybrid LinUCB over ``config.n_arms`` arms with ``config.n_arm_features`` features each.

    >>> config = LinUCBConfig(n_arms=1, n_features=1, n_arm_features=1, alpha=0.0)
    >>> policy = HybridLinUCB(config, arm_features=[[1.0]])
    >>> _ = policy.update(0, [1.0], 2.0)
    >>> from caldec.models.bandits.arms import with_new_arm
    >>> grown = with_new_arm(policy, [1.0])  # scored from the shared part before any reward
    >>> bool(grown.score([1.0]).mean[1] > 0)
    True
    """

    A0_factor_: FloatArray  # the lower Cholesky factor of A0
    beta_: FloatArray
    _learning = False

    def __init__(self, config: LinUCBConfig, arm_features: ArrayLike | None = None) -> None:
        if config.n_arm_features < 1:
            raise ModelInputError("a hybrid model needs n_arm_features >= 1")
        super().__init__(config)
        k_arms, d, m = config.n_arms, config.n_features, config.n_arm_features
        shared = d * m
        self.arm_features_: FloatArray = np.zeros((k_arms, m))
        if arm_features is not None:
            self.arm_features_ = self._all_features(arm_features)
        self.B_: FloatArray = np.zeros((k_arms, d, shared))
        self.zz_: FloatArray = config.ridge * np.eye(shared)  # ridge I + sum z z^T
        self.rz_: FloatArray = np.zeros(shared)  # sum r z
        self.A0_: FloatArray = self.zz_.copy()
        self.b0_: FloatArray = np.zeros(shared)
        self._solve()

    # ------------------------------------------------------------------ arms
    def set_arm_features(self, arm: int, features: ArrayLike) -> None:
        """Describe ``arm`` anew: what it learned stays, later scores use ``features``."""
        a = self._arm(arm)
        self.arm_features_[a] = self._features(features, ndim=1)

    def shared_rows(self, arms: ArrayLike, contexts: FloatArray) -> FloatArray:
        """``z = vec(x w_a^T)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``, ``(n, d m)``."""
        w = self.arm_features_[np.asarray(arms, dtype=np.int64)]
        return (contexts[:, :, None] * w[:, None, :]).reshape(contexts.shape[0], -1)

    # ---------------------------------------------------------------- scoring
    def mean_and_leverage(self, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Per arm the hybrid mean ``z_a . beta + x . theta_a`` and the leverage of the joint
        posterior (module docstring); ``contexts`` one ``(d,)`` context or ``(K, d)``."""
        x = self._checked(self._contexts(contexts))
        k_arms, d = self.config.n_arms, self.config.n_features
        arms = np.arange(k_arms)
        if x.ndim == 1:
            u = (self.A_inv_.reshape(k_arms * d, d) @ x).reshape(k_arms, d)
            own = self.theta_ @ x
            x = np.broadcast_to(x, (k_arms, d))
        else:
            u = (self.A_inv_ @ x[:, :, None])[:, :, 0]
            own = np.sum(self.theta_ * x, axis=1)
        z = self.shared_rows(arms, x)
        gap = z - (u[:, None, :] @ self.B_)[:, 0, :]  # z - B_a^T u_a
        solved = linalg.solve_triangular(self.A0_factor_, gap.T, lower=True, check_finite=False)
        leverage = np.sum(solved * solved, axis=0) + np.sum(u * x, axis=1)
        return z @ self.beta_ + own, np.maximum(leverage, 0.0)

    def predict_rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Gaussian ``(mean, std)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        x = self._checked(as_finite_array(contexts, "contexts", ndim=2))
        if arm_idx.ndim != 1 or arm_idx.shape[0] != x.shape[0]:
            raise ModelInputError("arms and contexts must have the same length")
        if x.shape[1] != self.config.n_features:
            raise ModelInputError(f"contexts must have {self.config.n_features} columns")
        if np.any((arm_idx < 0) | (arm_idx >= self.config.n_arms)):
            raise ModelInputError("arm index out of range")
        mean, std = np.empty(x.shape[0]), np.empty(x.shape[0])
        sigma = self.noise_std()
        for arm in np.unique(arm_idx):
            rows = arm_idx == arm
            xa = x[rows]
            u = xa @ self.A_inv_[arm]  # A_inv is symmetric
            z = self.shared_rows(np.full(xa.shape[0], arm), xa)
            solved = linalg.solve_triangular(
                self.A0_factor_, (z - u @ self.B_[arm]).T, lower=True, check_finite=False
            )
            leverage = np.sum(solved * solved, axis=0) + np.sum(u * xa, axis=1)
            mean[rows] = z @ self.beta_ + xa @ self.theta_[arm]
            std[rows] = sigma[arm] * np.sqrt(np.maximum(leverage, 0.0))
        return mean, std

    # ------------------------------------------------------------------ noise
    def shared_noise_var(self) -> float:
        """The residual variance of the joint fit (module docstring), shrunk to 1."""
        config = self.config
        explained = float(self.rz_ @ self.beta_) + float(np.sum(self.b_ * self.theta_))
        penalty = config.ridge * (
            float(self.beta_ @ self.beta_) + float(np.sum(self.theta_ * self.theta_))
        )
        rss = float(self.sum_r2_.sum()) - explained - penalty
        n = int(self.n_.sum())
        own = int(np.minimum(self.n_, config.n_features).sum())
        dof = max(n - config.n_features * config.n_arm_features - own, 0)
        nu0 = config.noise_prior_weight
        return (nu0 + max(rss, 0.0)) / (nu0 + dof)

    def noise_var(self) -> FloatArray:
        return np.full(self.config.n_arms, self.shared_noise_var())

    def arm_noise_var(self, arm: int) -> float:
        return self.shared_noise_var()

    # --------------------------------------------------------------- learning
    def update(self, arm: int, context: ArrayLike, reward: float) -> Self:
        """Learn one reward of ``arm`` at ``context`` (Algorithm 2's update); all or nothing."""
        a = self._arm(arm)
        k_arms, d = self.config.n_arms, self.config.n_features
        x = np.asarray(context, dtype=np.float64)
        if x.shape == (k_arms, d):
            x = x[a]
        if x.shape != (d,):
            raise ModelInputError(f"context must have shape ({d},), got {x.shape}")
        if not all_finite(x):
            raise ModelInputError("context must contain only finite values")
        self._checked(x)
        r = float(reward)
        if not (math.isfinite(r) and abs(r) <= MAX_MAGNITUDE):
            raise ModelInputError(
                f"reward must be finite and at most {MAX_MAGNITUDE:g} in magnitude"
            )
        saved = self.checkpoint([a])
        try:
            self._learn_hybrid(a, x, r)
            finite = all(
                np.isfinite(v).all() for v in (self.A0_, self.b0_, self.beta_, self.theta_)
            ) and self._arm_finite(a)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            finite = False
        if not finite:
            self.restore(saved)
            raise ModelInputError(
                "learning this reward would overflow the model (context or reward too large "
                "for the policy's accumulated state); nothing was learned"
            )
        return self

    def _learn_hybrid(self, a: int, x: FloatArray, r: float) -> None:
        z = self.shared_rows([a], x[None])[0]
        self._shared_term(a, -1.0)  # arm a's old B^T A^-1 B out of A0 (and b0) ...
        a_inv_x = self.A_inv_[a] @ x
        self._learning = True  # a refactor within leaves A0 to this update
        try:
            RidgeArms._learn(self, a, x, r, a_inv_x, 1.0 + float(x @ a_inv_x), float(x @ x))
        finally:
            self._learning = False
        self.B_[a] += np.outer(x, z)
        self.zz_ += np.outer(z, z)
        self.rz_ += r * z
        self.A0_ += np.outer(z, z)
        self.b0_ += r * z
        self._shared_term(a, 1.0)  # ... and its new one in
        self._solve()

    def _shared_term(self, a: int, sign: float) -> None:
        """Take arm ``a``'s ``B^T A^-1 B`` and ``B^T A^-1 b`` out of ``A0`` and ``b0`` (``sign``
        -1: add them back to the totals before elimination) or put them in (+1)."""
        left = self.B_[a].T @ self.A_inv_[a]
        self.A0_ -= sign * (left @ self.B_[a])
        self.b0_ -= sign * (left @ self.b_[a])

    def rebuild_shared(self) -> None:
        """``A0`` and ``b0`` anew from the totals and every arm (after rows were taken out)."""
        left = np.swapaxes(self.B_, 1, 2) @ self.A_inv_  # (K, d m, d)
        self.A0_ = self.zz_ - np.sum(left @ self.B_, axis=0)
        self.b0_ = self.rz_ - np.sum((left @ self.b_[:, :, None])[:, :, 0], axis=0)
        self._solve()

    def _solve(self) -> None:
        """``beta`` and every ``theta_a`` from the statistics (``A_inv`` kept as updated)."""
        self.A0_ = (self.A0_ + self.A0_.T) / 2  # symmetric to the last bit, for Cholesky
        self.A0_factor_ = _factor(self.A0_)
        self.beta_ = linalg.cho_solve((self.A0_factor_, True), self.b0_, check_finite=False)
        residual = self.b_ - self.B_ @ self.beta_  # b_a - B_a beta, (K, d)
        self.theta_ = (self.A_inv_ @ residual[:, :, None])[:, :, 0]

    def refactor(self, arm: int) -> None:
        """``A_a^-1`` anew from ``A_a``; ``A0`` follows the new inverse."""
        a = self._arm(arm)
        if self._learning:
            super().refactor(a)
            return
        self._shared_term(a, -1.0)
        super().refactor(a)
        self._shared_term(a, 1.0)
        self._solve()

    # ------------------------------------------------------------ checkpoints
    _SHARED = ("zz_", "rz_", "A0_", "b0_", "beta_", "theta_", "A0_factor_")

    def checkpoint(self, arms: ArrayLike) -> dict[str, Any]:
        saved = super().checkpoint(arms)
        saved["hybrid_B"] = self.B_[saved["arms"]].copy()
        saved["hybrid_features"] = self.arm_features_[saved["arms"]].copy()
        for name in self._SHARED:
            saved[f"hybrid_{name}"] = getattr(self, name).copy()
        return saved

    def restore(self, saved: dict[str, Any]) -> None:
        super().restore(saved)
        self.B_[saved["arms"]] = saved["hybrid_B"]
        self.arm_features_[saved["arms"]] = saved["hybrid_features"]
        for name in self._SHARED:
            setattr(self, name, saved[f"hybrid_{name}"].copy())

    # ------------------------------------------------------------ persistence
    def regression_state(self) -> dict[str, Any]:
        """``RidgeArms``' per-arm arrays plus each arm's features and ``B_a`` (per arm, so a
        new arm is one more row of each) and the shared totals (``hybrid``)."""
        state = super().regression_state()
        state["arm_features"] = self.arm_features_.copy()
        state["B"] = self.B_.copy()
        state["hybrid"] = {
            "zz": self.zz_.copy(), "rz": self.rz_.copy(), "A0": self.A0_.copy(),
            "b0": self.b0_.copy(),
        }  # fmt: skip
        return state

    def load_state(self, state: dict[str, Any]) -> Self:
        super().load_state(state)
        k_arms, d = self.config.n_arms, self.config.n_features
        shared = d * self.config.n_arm_features
        features = np.asarray(state["arm_features"], dtype=np.float64)
        big_b = np.asarray(state["B"], dtype=np.float64)
        if features.shape != (k_arms, self.config.n_arm_features) or big_b.shape != (
            k_arms, d, shared
        ):  # fmt: skip
            raise ModelInputError("the hybrid state does not match the policy's shape")
        self.arm_features_, self.B_ = features.copy(), big_b.copy()
        totals = state["hybrid"]
        for name in ("zz", "rz", "A0", "b0"):
            setattr(self, f"{name}_", np.array(totals[name], dtype=np.float64))
        self._solve()
        return self

    # ---------------------------------------------------------------- inputs
    def _checked(self, x: FloatArray) -> FloatArray:
        if np.any(np.abs(x) > MAX_MAGNITUDE):
            raise ModelInputError(
                f"a hybrid model takes contexts of magnitude at most {MAX_MAGNITUDE:g}"
            )
        return x

    def _all_features(self, features: ArrayLike) -> FloatArray:
        w = self._features(features, ndim=2).copy()
        if w.shape[0] != self.config.n_arms:
            raise ModelInputError(f"arm features must have {self.config.n_arms} rows, one per arm")
        return w

    def _features(self, features: ArrayLike, ndim: int) -> FloatArray:
        w = as_finite_array(features, "arm features", ndim=ndim)
        m = self.config.n_arm_features
        if w.shape[-1] != m or np.any(np.abs(w) > MAX_MAGNITUDE):
            raise ModelInputError(
                f"arm features must be {m} finite numbers of magnitude <= {MAX_MAGNITUDE:g}"
            )
        return w
