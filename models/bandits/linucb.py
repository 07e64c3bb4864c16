"""Disjoint LinUCB (Li et al., 2010) with Sherman-Morrison updates.

Per arm ``a`` the policy keeps

    A_a = lambda * I + sum_t x_t x_t^T,    b_a = sum_t r_t x_t,    theta_a = A_a^-1 b_a

and scores a context ``x`` by the Gaussian ``N(mu_a, s_a^2)`` with ``mu_a = x . theta_a`` and
``s_a = sigma_hat * sqrt(x^T A_a^-1 x)``. LinUCB picks the arm with the largest
``mu_a + alpha * s_a``, which is the ``Phi(alpha)``-quantile of that Gaussian
(NOTES section 3). ``A_a^-1`` is kept up to date with rank-1 Sherman-Morrison updates and
recomputed from ``A_a`` by a Cholesky factorisation every ``refactor_every`` updates of that
arm, so rounding errors never accumulate and no matrix is inverted per request.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.blas import dger

from models.errors import ModelInputError
from models.types import FloatArray
from models.validation import as_finite_array

# [ours] While an arm's mass sum |x|^2 and sum r^2 stay below this (and ridge >= 1e-50), every
# quantity derived from them (|b| <= sqrt(sum r^2 * mass), |theta| <= |b| / ridge, the residual
# noise) is provably finite, so ``update`` skips its checks; beyond it every update is checked.
SAFE_MASS = 1e100
_ARM_ARRAYS = ("A_", "A_inv_", "b_", "theta_", "n_", "sum_r2_", "mass_", "since_refactor_")


def _all_finite(x: FloatArray) -> bool:
    """Whether every entry is finite: one sum, since NaN and inf propagate through it (a sum
    that overflows is refused too: such contexts would overflow the scores anyway)."""
    return math.isfinite(float(x.sum()))


@dataclass(frozen=True)
class LinUCBConfig:
    """Parameters of a disjoint LinUCB policy.

    Parameters
    ----------
    n_arms, n_features
        Number of arms ``K`` and context dimension ``d``.
    alpha
        Exploration width: the score is ``mu + alpha * std``.
    ridge
        ``lambda`` of the ridge prior ``A = lambda * I``.
    estimate_noise
        Scale ``std`` by the per-arm residual standard deviation ``sigma_hat`` (``noise_var``).
    noise_prior_weight
        ``nu_0``: pseudo-observations of the prior noise variance 1 in ``sigma_hat^2``.
    refactor_every
        Recompute ``A^-1`` from ``A`` by Cholesky after this many rank-1 updates of an arm.
    """

    n_arms: int
    n_features: int
    alpha: float = 1.0
    ridge: float = 1.0
    estimate_noise: bool = False
    refactor_every: int = 256
    noise_prior_weight: float = 2.0

    def __post_init__(self) -> None:
        if self.n_arms < 1:
            raise ModelInputError("n_arms must be at least 1")
        if self.n_features < 1:
            raise ModelInputError("n_features must be at least 1")
        if not np.isfinite(self.alpha) or self.alpha < 0:
            raise ModelInputError("alpha must be finite and non-negative")
        if not np.isfinite(self.ridge) or self.ridge <= 0:
            raise ModelInputError("ridge must be finite and positive")
        if self.refactor_every < 1:
            raise ModelInputError("refactor_every must be at least 1")
        if not math.isfinite(self.noise_prior_weight) or self.noise_prior_weight <= 0:
            raise ModelInputError("noise_prior_weight must be finite and positive")


@dataclass(slots=True)  # not frozen: a frozen init costs a microsecond on the hot path
class ArmScores:
    """Per-arm Gaussian (``mean``, ``std``) of the expected reward and the score ``ucb`` that
    ``select`` maximises. CalLinUCB adds ``expected`` (the recalibrated expected reward) and
    ``forecast_std`` (the standard deviation of its predictive forecast of one reward)."""

    mean: FloatArray
    std: FloatArray
    ucb: FloatArray
    expected: FloatArray | None = None
    forecast_std: FloatArray | None = None


class LinUCB:
    """Disjoint LinUCB: one ridge regression per arm, upper-confidence-bound selection.

    >>> policy = LinUCB(LinUCBConfig(n_arms=2, n_features=2, alpha=0.0))
    >>> _ = policy.update(1, [1.0, 0.0], 1.0)
    >>> int(policy.select([1.0, 0.0])[0])
    1
    """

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
        self._alpha_z: FloatArray | None = None

    # ----------------------------------------------------------------- inputs
    def _contexts(self, contexts: ArrayLike) -> FloatArray:
        """A checked ``(d,)`` context shared by every arm, or ``(K, d)`` contexts, one per arm."""
        k, d = self.config.n_arms, self.config.n_features
        x = np.asarray(contexts, dtype=np.float64)
        if x.shape != (d,) and x.shape != (k, d):
            raise ModelInputError(f"context must have shape ({d},) or ({k}, {d}), got {x.shape}")
        if not _all_finite(x):
            raise ModelInputError("context must contain only finite values")
        return x

    def _arm(self, arm: int) -> int:
        if not 0 <= int(arm) < self.config.n_arms:
            raise ModelInputError(f"arm must be in [0, {self.config.n_arms}), got {arm}")
        return int(arm)

    # ---------------------------------------------------------------- scoring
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

    def mean_and_leverage(self, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Per arm ``mu_a = x . theta_a`` and the leverage ``v_a = x^T A_a^-1 x``."""
        x = self._contexts(contexts)
        k, d = self.config.n_arms, self.config.n_features
        if x.ndim == 1:  # one matrix-vector product for all arms: (K d, d) @ (d,)
            mean = self.theta_ @ x
            var = (self.A_inv_.reshape(k * d, d) @ x).reshape(k, d) @ x
        else:
            mean = np.sum(x * self.theta_, axis=1)
            var = np.sum((self.A_inv_ @ x[:, :, None])[:, :, 0] * x, axis=1)
        return mean, np.maximum(var, 0.0)

    def predict(self, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Return the per-arm Gaussian ``(mean, std)`` of the expected reward."""
        mean, var = self.mean_and_leverage(contexts)
        std = np.sqrt(var)
        if self.config.estimate_noise:
            std *= self.noise_std()
        return mean, std

    def predict_rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Gaussian ``(mean, std)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        x = as_finite_array(contexts, "contexts", ndim=2)
        if arm_idx.ndim != 1 or arm_idx.shape[0] != x.shape[0]:
            raise ModelInputError("arms and contexts must have the same length")
        if x.shape[1] != self.config.n_features:
            raise ModelInputError(f"contexts must have {self.config.n_features} columns")
        if np.any((arm_idx < 0) | (arm_idx >= self.config.n_arms)):
            raise ModelInputError("arm index out of range")
        mean = np.empty(x.shape[0])
        std = np.empty(x.shape[0])
        sigma = self.noise_std()
        for arm in np.unique(arm_idx):
            rows = arm_idx == arm
            xa = x[rows]
            mean[rows] = xa @ self.theta_[arm]
            var = np.einsum("nd,de,ne->n", xa, self.A_inv_[arm], xa)
            std[rows] = sigma[arm] * np.sqrt(np.maximum(var, 0.0))
        return mean, std

    def exploration_z(self, mean: FloatArray, std: FloatArray) -> FloatArray:
        """Standard-normal quantile each arm's score sits at: ``alpha`` for plain LinUCB."""
        return np.full(self.config.n_arms, self.config.alpha)

    def _z(self) -> FloatArray:
        """``exploration_z`` as used on the hot path (subclasses cache it)."""
        if self._alpha_z is None:
            self._alpha_z = np.full(self.config.n_arms, self.config.alpha)
        return self._alpha_z

    def score(self, contexts: ArrayLike) -> ArmScores:
        """Score every arm: ``ucb = mean + z * std`` with ``z`` from ``exploration_z``."""
        mean, std = self.predict(contexts)
        ucb = mean + self._z() * std
        return ArmScores(mean=mean, std=std, ucb=ucb)

    def select(
        self,
        contexts: ArrayLike,
        rng: np.random.Generator | Callable[[], np.random.Generator] | None = None,
    ) -> tuple[int, ArmScores]:
        """Return the arm with the largest score and all scores.

        Ties are broken uniformly at random with ``rng`` (a generator, or a function that makes
        one, called only when there is a tie), or by the lowest index without one.
        """
        scores = self.score(contexts)
        arm = int(np.argmax(scores.ucb))
        top = float(scores.ucb[arm])
        if not math.isfinite(top):  # NaN is its own argmax; inf would empty the tie set (under
            # the input bounds no score can overflow to -inf, so the top one tells)
            raise ModelInputError(
                "the scores overflow at this context (values too large for the policy's "
                "state): nothing was chosen"
            )
        if rng is None:
            return arm, scores
        tied = scores.ucb >= top - 1e-12 * (1.0 + abs(top))
        if np.count_nonzero(tied) == 1:
            return arm, scores
        generator = rng if isinstance(rng, np.random.Generator) else rng()
        return int(generator.choice(np.flatnonzero(tied))), scores

    # --------------------------------------------------------------- learning
    def update(self, arm: int, context: ArrayLike, reward: float) -> Self:
        """Add one observed ``reward`` for ``arm`` at ``context``; returns ``self``.

        ``A^-1 <- A^-1 - (A^-1 x)(A^-1 x)^T / (1 + x^T A^-1 x)`` (Sherman-Morrison).
        """
        a = int(arm)
        k, d = self.config.n_arms, self.config.n_features
        if not 0 <= a < k:
            raise ModelInputError(f"arm must be in [0, {k}), got {arm}")
        x = np.asarray(context, dtype=np.float64)
        if x.shape == (k, d):
            x = x[a]
        if x.shape != (d,):
            raise ModelInputError(f"context must have shape ({d},), got {x.shape}")
        r = float(reward)
        s, r2 = float(x @ x), r * r  # NaN and inf propagate: finite iff x and r^2 are finite
        if not (math.isfinite(s) and math.isfinite(r2)):
            raise ModelInputError("context and reward must be finite (and |reward| < 1e154)")
        a_inv_x = self.A_inv_[a] @ x
        denom = 1.0 + float(x @ a_inv_x)
        load = self._load[a] + s + r2  # mass + sum r^2 after this update (plain floats: fast)
        safe = (
            load < SAFE_MASS
            and 1.0 - 1e-9 <= denom < SAFE_MASS
            and self._fast_ok
            and a not in self._stale  # the last refactor failed: the inverse has drifted
        )
        if safe:
            self._learn(a, x, r, a_inv_x, denom, s)
        else:
            self._learn_checked(a, x, r, a_inv_x, denom)
        return self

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
            and _all_finite(self.b_[a])
            and _all_finite(self.theta_[a])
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

    def update_many(self, arms: ArrayLike, contexts: ArrayLike, rewards: ArrayLike) -> Self:
        """Apply ``update`` to each row in order; returns ``self``."""
        arm_array = np.asarray(arms)
        x = as_finite_array(contexts, "contexts", ndim=2)
        r = as_finite_array(rewards, "rewards", ndim=1)
        if not arm_array.shape[0] == x.shape[0] == r.shape[0]:
            raise ModelInputError("arms, contexts and rewards must have the same length")
        if np.any((arm_array < 0) | (arm_array >= self.config.n_arms)):
            raise ModelInputError(f"arms must be in [0, {self.config.n_arms})")
        if x.shape[1] != self.config.n_features:
            raise ModelInputError(f"contexts must have {self.config.n_features} columns")
        for arm, row, reward in zip(arm_array, x, r, strict=True):
            self.update(int(arm), row, float(reward))
        return self

    def refactor(self, arm: int) -> None:
        """Recompute ``A_a^-1`` exactly from ``A_a`` by Cholesky factorisation."""
        a = self._arm(arm)
        factor = cho_factor(self.A_[a], lower=True)
        self.A_inv_[a] = cho_solve(factor, np.eye(self.config.n_features))
        self.since_refactor_[a] = 0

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
