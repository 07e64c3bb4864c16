"""Disjoint LinUCB (Li et al., 2010) with Sherman-Morrison updates.

Per arm ``a`` the policy keeps

    A_a = lambda * I + sum_t x_t x_t^T,    b_a = sum_t r_t x_t,    theta_a = A_a^-1 b_a

and scores a context ``x`` by the Gaussian ``N(mu_a, s_a^2)`` with ``mu_a = x . theta_a`` and
``s_a = sigma_hat * sqrt(x^T A_a^-1 x)``. LinUCB picks the arm with the largest
``mu_a + alpha * s_a``, which is the ``Phi(alpha)``-quantile of that Gaussian
(docs/paper-notes.md, section 3). ``A_a^-1`` is kept up to date with rank-1 Sherman-Morrison
updates and recomputed from ``A_a`` by a Cholesky factorisation every ``refactor_every`` updates
of that arm, so rounding errors never accumulate and no matrix is inverted per request.

The regressions themselves (their arrays, the rank-1 update, the checked update path near the
float range, checkpoints and persistence) are ``models.bandits.ridge.RidgeArms``; the
configuration is ``models.bandits.config.LinUCBConfig``. This module is the policy: scores,
selection and the input checks of an update.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.config import LinUCBConfig
from caldec.models.bandits.ridge import RidgeArms, all_finite
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

__all__ = ["SAFE_MASS", "ArmScores", "LinUCB", "LinUCBConfig", "ThompsonTransform"]

# [ours] While an arm's mass sum |x|^2 and sum r^2 stay below this (and ridge >= 1e-50), every
# quantity derived from them (|b| <= sqrt(sum r^2 * mass), |theta| <= |b| / ridge, the residual
# noise) is provably finite, so ``update`` skips its checks; beyond it every update is checked.
SAFE_MASS = 1e100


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


@dataclass(frozen=True)
class ThompsonTransform:
    """Arm ``a``'s Thompson draw is ``c[a] + s[a] * T_a(z)``, ``z ~ N(0, 1)``, with ``T_a`` the
    identity or, for the arms listed in ``tables``, ``np.interp(z, Z_GRID, t)``."""

    c: FloatArray
    s: FloatArray
    tables: list[tuple[FloatArray, Any]]
    # for the exact probability: each arm's row of ``nodes`` (its map at the quadrature nodes)
    # and of ``cdfs`` (its draw's CDF on ``U_GRID``, flattened); ``None``: all the identity
    rows: Any = None
    nodes: FloatArray | None = None
    cdfs: FloatArray | None = None
    # each row's draw map on ``Z_GRID`` (row ``i`` the ``t`` of ``tables[i - 1]``; row 0 unused)
    maps: FloatArray | None = None


class LinUCB(RidgeArms):
    """Disjoint LinUCB: one ridge regression per arm, upper-confidence-bound selection.

    >>> policy = LinUCB(LinUCBConfig(n_arms=2, n_features=2, alpha=0.0))
    >>> _ = policy.update(1, [1.0, 0.0], 1.0)
    >>> int(policy.select([1.0, 0.0])[0])
    1
    """

    def __init__(self, config: LinUCBConfig) -> None:
        super().__init__(config)
        self._alpha_z: FloatArray | None = None

    # ----------------------------------------------------------------- inputs
    def _contexts(self, contexts: ArrayLike) -> FloatArray:
        """A checked ``(d,)`` context shared by every arm, or ``(K, d)`` contexts, one per arm."""
        k, d = self.config.n_arms, self.config.n_features
        x = np.asarray(contexts, dtype=np.float64)
        if x.shape != (d,) and x.shape != (k, d):
            raise ModelInputError(f"context must have shape ({d},) or ({k}, {d}), got {x.shape}")
        if not all_finite(x):
            raise ModelInputError("context must contain only finite values")
        return x

    # ---------------------------------------------------------------- scoring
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

    def _rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[np.ndarray, FloatArray]:
        """Checked ``(arm indices, contexts (n, d))`` of ``predict_rows``."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        x = as_finite_array(contexts, "contexts", ndim=2)
        if arm_idx.ndim != 1 or arm_idx.shape[0] != x.shape[0]:
            raise ModelInputError("arms and contexts must have the same length")
        if x.shape[1] != self.config.n_features:
            raise ModelInputError(f"contexts must have {self.config.n_features} columns")
        if np.any((arm_idx < 0) | (arm_idx >= self.config.n_arms)):
            raise ModelInputError("arm index out of range")
        return arm_idx, x

    def predict_rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Gaussian ``(mean, std)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``."""
        arm_idx, x = self._rows(arms, contexts)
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

    def exploration_z(self) -> FloatArray:
        """Standard-normal quantile each arm's score sits at: ``alpha`` for plain LinUCB."""
        return self._z().copy()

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

    def thompson_transform(
        self, contexts: ArrayLike, scores: ArmScores | None = None
    ) -> ThompsonTransform | None:
        """The draws' form, ``N(mu, s^2) = mu + s z`` (for the exact probability); ``scores``
        of the same contexts, when at hand, save scoring the arms again."""
        if scores is not None:
            return ThompsonTransform(scores.mean, scores.std, [])
        mean, std = self.predict(contexts)
        return ThompsonTransform(mean, std, [])

    def thompson_draws(self, contexts: ArrayLike, n: int, rng: np.random.Generator) -> FloatArray:
        """``n`` draws ``(n, K)`` of each arm's mean reward from its posterior ``N(mu, s^2)``
        (``models.bandits.exploration``'s ``thompson``)."""
        mean, std = self.predict(contexts)
        return mean + std * rng.standard_normal((int(n), mean.shape[0]))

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
