"""LinUCB with hybrid linear models (Li et al., 2010, Algorithm 2): arms described by features.

Arm ``a`` has features ``w_a`` (``m`` numbers, ``config.n_arm_features``). Its expected reward at
context ``x`` (``d`` numbers) is a shared part over the context crossed with the arm's features
plus the arm's own part,

    E[r | x, a] = z_a . beta + x . theta_a,    z_a = vec(x w_a^T) = W_a x  (d * m numbers),

so what one arm teaches ``beta`` scores every arm with similar features, and a new arm is scored
from its features before its first reward. ``beta`` and every ``theta_a`` are the joint ridge
regression (``lambda = ridge`` on each block). Algorithm 2 keeps it by block elimination,

    A0 = lambda I + sum z z^T - sum_a B_a^T A_a^-1 B_a,   b0 = sum r z - sum_a B_a^T A_a^-1 b_a,
    A_a = lambda I + sum x x^T,   B_a = sum x z^T,   b_a = sum r x   (over arm a's rewards),

which subtracts quantities of the size of ``sum z z^T`` from each other and so loses every digit
where contexts are large (a review found 220 of 300 rewards refused at ``|x|`` about 1e4). Since
``z = W_a x``, ``B_a = (A_a - lambda I) W_a^T``, and the same quantities are, exactly and without
cancellation [ours: the algebra of Algorithm 2 with that substitution],

    A0 = lambda I + lambda sum_a (I - lambda A_a^-1) (x) w_a w_a^T     (a Kronecker product),
    b0 = lambda sum_a vec(A_a^-1 b_a w_a^T),    beta = A0^-1 b0,
    theta_a = A_a^-1 b_a - (I - lambda A_a^-1) v_a,    v_a = W_a^T beta = B w_a  (B: beta as d x m),

and a forecast's mean is ``x . (v_a + theta_a)`` and its leverage (``[z; x]``'s quadratic form
in the joint posterior's inverse, Li et al.'s ``s_{t,a}``) is
``lambda^2 vec(u w_a^T)^T A0^-1 vec(u w_a^T) + x^T u`` with ``u = A_a^-1 x``. So the model is
each arm's ``A_a`` and ``b_a``, which are ``RidgeArms``' own arrays, kept as for disjoint LinUCB
(Sherman-Morrison, a Cholesky refactor every ``refactor_every`` updates of an arm), plus the
arms' features and ``A0``. Scores, selection, Thompson draws and every rule built on them are
disjoint LinUCB's (``models.bandits.linucb``), read from this mean and leverage. ``CalLinUCB``
over this model is ``models.bandits.hybrid_callinucb``.

[ours] An update changes only its arm's term of ``A0`` (``lambda^2 (A_a^-1 before - after) (x)
w_a w_a^T``, no large numbers); ``A0`` is rebuilt from every arm every ``refactor_every``
updates, and its Cholesky factor, ``beta`` and every ``theta_a`` after each update (``A0`` is
``d m`` square: 200 for d = 20, m = 10). A decision costs one triangular solve of the
``(K, d m)`` rows against that factor. Describing an arm anew (``set_arm_features``) re-reads its
evidence through the new features (the model is the joint fit of every reward with today's
features). With ``estimate_noise`` one residual noise serves every arm:
``sigma^2 = (nu_0 + RSS) / (nu_0 + max(n - d m - sum_a min(n_a, d), 0))`` with the joint fit's
residual sum of squares.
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
# (x w^T, r x w^T) must stay far inside the float range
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
    coef_: FloatArray  # v_a + theta_a per arm: the mean is x . coef_a
    _learning = False

    def __init__(self, config: LinUCBConfig, arm_features: ArrayLike | None = None) -> None:
        if config.n_arm_features < 1:
            raise ModelInputError("a hybrid model needs n_arm_features >= 1")
        super().__init__(config)
        k_arms, m = config.n_arms, config.n_arm_features
        shared = config.n_features * m
        self.arm_features_: FloatArray = np.zeros((k_arms, m))
        if arm_features is not None:
            self.arm_features_ = self._all_features(arm_features)
        self.A0_: FloatArray = config.ridge * np.eye(shared)
        self.b0_: FloatArray = np.zeros(shared)
        self.updates_since_rebuild_ = 0
        self._solve()

    # ------------------------------------------------------------------ arms
    def set_arm_features(self, arm: int, features: ArrayLike) -> None:
        """Describe ``arm`` anew; its evidence is re-read through ``features``."""
        a = self._arm(arm)
        w = self._features(features, ndim=1)
        lam = self.config.ridge
        old = self.arm_features_[a].copy()
        keep = np.eye(self.config.n_features) - lam * self.A_inv_[a]
        self.A0_ += lam * np.kron(keep, np.outer(w, w) - np.outer(old, old))
        own = self.A_inv_[a] @ self.b_[a]
        self.b0_ += lam * np.outer(own, w - old).ravel()
        self.arm_features_[a] = w
        self._solve()

    def shared_rows(self, arms: ArrayLike, contexts: FloatArray) -> FloatArray:
        """``z = vec(x w_a^T)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``, ``(n, d m)``."""
        w = self.arm_features_[np.asarray(arms, dtype=np.int64)]
        return (contexts[:, :, None] * w[:, None, :]).reshape(contexts.shape[0], -1)

    # ---------------------------------------------------------------- scoring
    def mean_and_leverage(self, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Per arm the hybrid mean and the leverage of the joint posterior (module docstring);
        ``contexts`` one ``(d,)`` context or ``(K, d)``."""
        x = self._checked(self._contexts(contexts))
        k_arms, d = self.config.n_arms, self.config.n_features
        if x.ndim == 1:
            u = (self.A_inv_.reshape(k_arms * d, d) @ x).reshape(k_arms, d)
            mean = self.coef_ @ x
            own = u @ x
        else:
            u = (self.A_inv_ @ x[:, :, None])[:, :, 0]
            mean = np.sum(self.coef_ * x, axis=1)
            own = np.sum(u * x, axis=1)
        gap = self.config.ridge * self.shared_rows(np.arange(k_arms), u)  # lambda vec(u w^T)
        solved = linalg.solve_triangular(self.A0_factor_, gap.T, lower=True, check_finite=False)
        return mean, np.maximum(np.sum(solved * solved, axis=0) + own, 0.0)

    def predict_rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Gaussian ``(mean, std)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``."""
        arm_idx, x = self._rows(arms, contexts)
        self._checked(x)
        mean, std = np.empty(x.shape[0]), np.empty(x.shape[0])
        sigma = self.noise_std()
        for arm in np.unique(arm_idx):
            rows = arm_idx == arm
            xa = x[rows]
            u = xa @ self.A_inv_[arm]  # A_inv is symmetric
            gap = self.config.ridge * self.shared_rows(np.full(xa.shape[0], arm), u)
            solved = linalg.solve_triangular(self.A0_factor_, gap.T, lower=True, check_finite=False)
            leverage = np.sum(solved * solved, axis=0) + np.sum(u * xa, axis=1)
            mean[rows] = xa @ self.coef_[arm]
            std[rows] = sigma[arm] * np.sqrt(np.maximum(leverage, 0.0))
        return mean, std

    # ------------------------------------------------------------------ noise
    def shared_noise_var(self) -> float:
        """The residual variance of the joint fit (module docstring), shrunk to 1:
        ``RSS = sum r^2 - w . b - lambda |w|^2`` for the joint solution ``w`` (``A w = b``),
        with ``w . b = sum_a b_a . (v_a + theta_a)``."""
        config = self.config
        explained = float(np.sum(self.b_ * self.coef_))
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
        """Learn one reward of ``arm`` at ``context``; all or nothing."""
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
        problem = None
        try:
            self._learn_hybrid(a, x, r)
            if not (
                all(np.isfinite(v).all() for v in (self.A0_, self.b0_, self.beta_, self.theta_))
                and self._arm_finite(a)
            ):
                problem = "would overflow the model"
        except np.linalg.LinAlgError:
            problem = "would make the model numerically singular"
        except (FloatingPointError, ValueError):
            problem = "would overflow the model"
        if problem is not None:
            self.restore(saved)
            raise ModelInputError(
                f"learning this reward {problem} (context or reward too large for the "
                "policy's accumulated state); nothing was learned"
            )
        return self

    def _learn_hybrid(self, a: int, x: FloatArray, r: float) -> None:
        before = self.A_inv_[a].copy()
        own_before = before @ self.b_[a]
        a_inv_x = before @ x
        self._learning = True  # a refactor within is counted in this update's difference
        try:
            RidgeArms._learn(self, a, x, r, a_inv_x, 1.0 + float(x @ a_inv_x), float(x @ x))
        finally:
            self._learning = False
        self.updates_since_rebuild_ += 1
        if self.updates_since_rebuild_ >= self.config.refactor_every:
            self._rebuild()  # A0 anew from every arm: what rounding its updates added goes
        else:
            self._move_term(a, before, own_before)
        self._solve()

    def _move_term(self, a: int, before: FloatArray, own_before: FloatArray) -> None:
        """Arm ``a``'s terms of ``A0`` and ``b0`` from its inverse ``before`` (and
        ``A_a^-1 b_a`` ``own_before``) to its present ones."""
        lam, w = self.config.ridge, self.arm_features_[a]
        self.A0_ += lam * lam * np.kron(before - self.A_inv_[a], np.outer(w, w))
        own = self.A_inv_[a] @ self.b_[a]
        self.b0_ += lam * np.outer(own - own_before, w).ravel()

    def rebuild_shared(self) -> None:
        """``A0`` and ``b0`` anew from every arm (after rows were taken out)."""
        self._rebuild()
        self._solve()

    def _rebuild(self) -> None:
        config = self.config
        lam, d, m = config.ridge, config.n_features, config.n_arm_features
        keep = np.eye(d)[None] - lam * self.A_inv_  # (K, d, d)
        w = self.arm_features_
        blocks = np.einsum("kij,ka,kb->iajb", keep, w, w).reshape(d * m, d * m)
        self.A0_ = lam * (np.eye(d * m) + blocks)
        own = (self.A_inv_ @ self.b_[:, :, None])[:, :, 0]
        self.b0_ = lam * np.einsum("ki,ka->ia", own, w).reshape(-1)
        self.updates_since_rebuild_ = 0

    def _solve(self) -> None:
        """``beta``, every ``theta_a`` and the means' coefficients from ``A0``, ``b0`` and the
        arms (``A_inv`` as kept)."""
        config = self.config
        self.A0_ = (self.A0_ + self.A0_.T) / 2  # symmetric to the last bit, for Cholesky
        self.A0_factor_ = _factor(self.A0_)
        self.beta_ = linalg.cho_solve((self.A0_factor_, True), self.b0_, check_finite=False)
        shared = self.arm_features_ @ self.beta_.reshape(config.n_features, -1).T  # v_a, (K, d)
        own = (self.A_inv_ @ self.b_[:, :, None])[:, :, 0]
        pulled = (self.A_inv_ @ shared[:, :, None])[:, :, 0]
        self.theta_ = own - shared + config.ridge * pulled
        self.coef_ = own + config.ridge * pulled  # v_a + theta_a

    def refactor(self, arm: int) -> None:
        """``A_a^-1`` anew from ``A_a``; ``A0`` follows the new inverse."""
        a = self._arm(arm)
        if self._learning:
            super().refactor(a)
            return
        before = self.A_inv_[a].copy()
        own_before = before @ self.b_[a]
        super().refactor(a)
        self._move_term(a, before, own_before)
        self._solve()

    # ------------------------------------------------------------ checkpoints
    _SHARED = ("A0_", "b0_", "beta_", "theta_", "coef_", "A0_factor_")

    def checkpoint(self, arms: ArrayLike) -> dict[str, Any]:
        saved = super().checkpoint(arms)
        saved["hybrid_features"] = self.arm_features_[saved["arms"]].copy()
        for name in self._SHARED:
            saved[f"hybrid_{name}"] = getattr(self, name).copy()
        saved["hybrid_since_rebuild"] = self.updates_since_rebuild_
        return saved

    def restore(self, saved: dict[str, Any]) -> None:
        super().restore(saved)
        self.arm_features_[saved["arms"]] = saved["hybrid_features"]
        for name in self._SHARED:
            setattr(self, name, saved[f"hybrid_{name}"].copy())
        self.updates_since_rebuild_ = int(saved["hybrid_since_rebuild"])

    # ------------------------------------------------------------ persistence
    def regression_state(self) -> dict[str, Any]:
        """``RidgeArms``' per-arm arrays plus each arm's features (per arm, so a new arm is one
        more row) and ``A0``, ``b0`` as kept (``hybrid``: a reload continues bit for bit)."""
        state = super().regression_state()
        state["arm_features"] = self.arm_features_.copy()
        state["hybrid"] = {
            "A0": self.A0_.copy(), "b0": self.b0_.copy(),
            "since_rebuild": self.updates_since_rebuild_,
        }  # fmt: skip
        return state

    def load_state(self, state: dict[str, Any]) -> Self:
        super().load_state(state)
        features = np.asarray(state["arm_features"], dtype=np.float64)
        if features.shape != self.arm_features_.shape:
            raise ModelInputError("the hybrid state does not match the policy's shape")
        self.arm_features_ = features.copy()
        totals = state["hybrid"]
        self.A0_ = np.array(totals["A0"], dtype=np.float64)
        self.b0_ = np.array(totals["b0"], dtype=np.float64)
        if self.A0_.shape != (features.shape[1] * self.config.n_features,) * 2:
            raise ModelInputError("the hybrid state does not match the policy's shape")
        self.updates_since_rebuild_ = int(totals.get("since_rebuild", 0))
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
