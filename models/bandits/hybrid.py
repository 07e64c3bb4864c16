"""LinUCB with hybrid linear models (Li et al., 2010, Algorithm 2): arms described by features.

Arm ``a`` has features ``w_a`` (``m`` numbers). Its expected reward at context ``x`` (``d``
numbers) is a shared part over the context crossed with the arm's features plus the arm's own
part,

    E[r | x, a] = z_a . beta + x . theta_a,    z_a = vec(x w_a^T)  (d * m numbers),

so what one arm teaches ``beta`` scores every arm with similar features, and a new arm is scored
from its features before its first reward. ``beta`` and every ``theta_a`` are the joint ridge
regression (``ridge`` on each block), kept by Algorithm 2's block elimination:

    A0 = ridge I + sum z z^T - sum_a B_a^T A_a^-1 B_a,   b0 = sum r z - sum_a B_a^T A_a^-1 b_a,
    A_a = ridge I + sum x x^T,   B_a = sum x z^T,   b_a = sum r x   (over arm a's rewards),
    beta = A0^-1 b0,   theta_a = A_a^-1 (b_a - B_a beta),

and the leverage of a forecast, ``[z; x]``'s quadratic form in the joint posterior's inverse,
is ``(z - v)^T A0^-1 (z - v) + x^T u`` with ``u = A_a^-1 x`` and ``v = B_a^T u`` (Li et al.'s
``s_{t,a}``, regrouped). The score is ``mean + alpha * sigma * sqrt(leverage)``, as disjoint
LinUCB's (``models.bandits.linucb``); ``sigma`` is 1, or the residual noise of all rewards with
``estimate_noise`` (one noise for the shared model, [ours]).

[ours] ``A0``'s Cholesky factor and the updated arm's ``A_a^-1`` are recomputed after each
update (``A0`` is ``d m`` square: 200 for d = 20, m = 10), so no rounding accumulates; a
decision costs one triangular solve of the ``(K, d m)`` rows against that factor. Arm features
may change (``set_arm_features``): later decisions and rewards use the new ones, the evidence
already learned stays as it was learned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import linalg
from scipy.linalg import lapack

from caldec.models.bandits.linucb import ArmScores
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array


@dataclass(frozen=True)
class HybridConfig:
    n_features: int  # d, the context's
    n_arm_features: int  # m, each arm's
    alpha: float = 1.0
    ridge: float = 1.0
    estimate_noise: bool = False

    def __post_init__(self) -> None:
        if self.n_features < 1 or self.n_arm_features < 1:
            raise ModelInputError("a hybrid model needs at least one context and one arm feature")
        if self.n_features * self.n_arm_features > 4096:
            raise ModelInputError("n_features * n_arm_features must be at most 4096")
        if not (self.alpha >= 0 and np.isfinite(self.alpha)):
            raise ModelInputError("alpha must be finite and non-negative")
        if not (1e-6 <= self.ridge <= 1e6):
            raise ModelInputError("ridge must be within [1e-6, 1e6]")


def _factor(a: FloatArray) -> FloatArray:
    """The lower Cholesky factor of a symmetric positive definite matrix (LAPACK's potrf)."""
    factor, info = lapack.dpotrf(a, lower=True, clean=True)
    if info != 0:
        raise np.linalg.LinAlgError("the matrix is not positive definite")
    return np.asarray(factor)


def _inverse(a: FloatArray) -> FloatArray:
    """The inverse of a symmetric positive definite matrix (or of each of a stack), from its
    Cholesky factor (LAPACK's potrf and potri)."""
    if a.ndim == 3:
        return np.stack([_inverse(m) for m in a]) if len(a) else a.copy()
    factor, info = lapack.dpotrf(a, lower=True)
    if info == 0:
        inverse, info = lapack.dpotri(factor, lower=True)
    if info != 0:
        raise np.linalg.LinAlgError("the matrix is not positive definite")
    return np.asarray(np.tril(inverse) + np.tril(inverse, -1).T)


class HybridLinUCB:
    """Hybrid LinUCB over arms with features ``arm_features`` ``(K, m)``.

    >>> policy = HybridLinUCB(HybridConfig(n_features=1, n_arm_features=1, alpha=0.0), [[1.0]])
    >>> _ = policy.update(0, [1.0], 2.0)
    >>> new = policy.add_arm([1.0])  # scored from the shared part before any reward of its own
    >>> bool(policy.score([1.0]).mean[new] > 0)
    True
    """

    A0_factor: FloatArray  # the lower Cholesky factor of A0
    beta: FloatArray
    theta: FloatArray

    def __init__(self, config: HybridConfig, arm_features: ArrayLike) -> None:
        self.config = config
        d, k = config.n_features, config.n_features * config.n_arm_features
        w = self._features(arm_features, ndim=2)
        n = w.shape[0]
        self.arm_features = w
        self.A0 = config.ridge * np.eye(k)
        self.b0 = np.zeros(k)
        self.A = np.repeat(config.ridge * np.eye(d)[None], n, axis=0)
        self.B = np.zeros((n, d, k))
        self.b = np.zeros((n, d))
        self.rz = np.zeros(k)  # sum r z, for the residual noise
        self.n_rewards, self.sum_sq = 0, 0.0
        self.A_inv = _inverse(self.A)
        self._solve()

    # ------------------------------------------------------------------ arms
    @property
    def n_arms(self) -> int:
        return int(self.arm_features.shape[0])

    def add_arm(self, features: ArrayLike) -> int:
        """A new arm with ``features``, fresh in its own part; its index."""
        w = self._features(features, ndim=1)
        d, k = self.config.n_features, self.A0.shape[0]
        self.arm_features = np.vstack([self.arm_features, w])
        self.A = np.concatenate([self.A, self.config.ridge * np.eye(d)[None]])
        self.A_inv = np.concatenate([self.A_inv, np.eye(d)[None] / self.config.ridge])
        self.B = np.concatenate([self.B, np.zeros((1, d, k))])
        self.b = np.concatenate([self.b, np.zeros((1, d))])
        self.theta = np.concatenate([self.theta, np.zeros((1, d))])
        return self.n_arms - 1

    def set_arm_features(self, arm: int, features: ArrayLike) -> None:
        """Describe ``arm`` anew: what it learned stays, later scores use ``features``."""
        self._arm(arm)
        self.arm_features[arm] = self._features(features, ndim=1)

    # ---------------------------------------------------------------- scoring
    def shared_rows(self, x: FloatArray) -> FloatArray:
        """``z_a = vec(x w_a^T)`` of every arm, ``(K, d m)``."""
        return (x[None, :, None] * self.arm_features[:, None, :]).reshape(self.n_arms, -1)

    def predict(self, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Per arm, the Gaussian ``(mean, std)`` of the expected reward at context ``x``."""
        x = self._context(contexts)
        z = self.shared_rows(x)
        u = self.A_inv @ x  # (K, d)
        v = np.einsum("kdj,kd->kj", self.B, u)  # B_a^T u_a, (K, d m)
        gap = z - v
        shared = linalg.solve_triangular(self.A0_factor, gap.T, lower=True, check_finite=False)
        leverage = np.sum(shared * shared, axis=0) + u @ x  # gap^T A0^-1 gap + x^T A_a^-1 x
        mean = z @ self.beta + self.theta @ x
        return mean, self.noise_std() * np.sqrt(np.maximum(leverage, 0.0))

    def score(self, contexts: ArrayLike) -> ArmScores:
        mean, std = self.predict(contexts)
        return ArmScores(mean=mean, std=std, ucb=mean + self.config.alpha * std)

    def select(self, contexts: ArrayLike) -> int:
        """The arm with the highest upper confidence bound (the first of equals)."""
        return int(np.argmax(self.score(contexts).ucb))

    def noise_std(self) -> float:
        """1, or with ``estimate_noise`` the residual noise ``sqrt((2 + RSS) / (2 + n))`` of
        the rewards learned (about the unit prior until there are some)."""
        if not self.config.estimate_noise:
            return 1.0
        explained = self.rz @ self.beta + np.sum(self.b * self.theta)  # b^T w of the joint fit
        rss = max(self.sum_sq - float(explained), 0.0)  # with the ridge penalty
        return float(np.sqrt((2.0 + rss) / (2.0 + self.n_rewards)))

    # ---------------------------------------------------------------- learning
    def update(self, arm: int, contexts: ArrayLike, reward: float) -> HybridLinUCB:
        """Learn one reward of ``arm`` at context ``x`` (Algorithm 2's update)."""
        self._arm(arm)
        x = self._context(contexts)
        if not np.isfinite(reward) or abs(reward) > 1e150:
            raise ModelInputError("reward must be finite and at most 1e150 in magnitude")
        z = self.shared_rows(x)[arm]
        a_inv, big_b, b = self.A_inv[arm], self.B[arm], self.b[arm]
        self.A0 += big_b.T @ a_inv @ big_b
        self.b0 += big_b.T @ (a_inv @ b)
        self.A[arm] += np.outer(x, x)
        self.B[arm] += np.outer(x, z)
        self.b[arm] += reward * x
        self.A_inv[arm] = _inverse(self.A[arm])
        a_inv, big_b, b = self.A_inv[arm], self.B[arm], self.b[arm]
        self.A0 += np.outer(z, z) - big_b.T @ a_inv @ big_b
        self.b0 += reward * z - big_b.T @ (a_inv @ b)
        self.A0 = (self.A0 + self.A0.T) / 2  # symmetric to the last bit, for Cholesky
        self.rz += reward * z
        self.n_rewards += 1
        self.sum_sq += reward * reward
        self._solve()
        return self

    def _solve(self) -> None:
        """``beta`` and every ``theta_a`` from the statistics (``A_inv`` kept by the caller)."""
        self.A0_factor = _factor(self.A0)
        self.beta = linalg.cho_solve((self.A0_factor, True), self.b0, check_finite=False)
        self.theta = np.einsum(
            "kde,ke->kd", self.A_inv, self.b - np.einsum("kdj,j->kd", self.B, self.beta)
        )

    # ---------------------------------------------------------------- state
    def to_state(self) -> dict[str, Any]:
        return {
            "arm_features": self.arm_features.copy(), "A0": self.A0.copy(), "b0": self.b0.copy(),
            "A": self.A.copy(), "B": self.B.copy(), "b": self.b.copy(), "rz": self.rz.copy(),
            "n_rewards": self.n_rewards, "sum_sq": self.sum_sq,
        }  # fmt: skip

    @classmethod
    def from_state(cls, config: HybridConfig, state: dict[str, Any]) -> HybridLinUCB:
        policy = cls(config, state["arm_features"])
        for name in ("A0", "b0", "A", "B", "b", "rz"):
            setattr(policy, name, np.array(state[name], dtype=np.float64))
        policy.n_rewards, policy.sum_sq = int(state["n_rewards"]), float(state["sum_sq"])
        policy.A_inv = _inverse(policy.A)
        policy._solve()
        return policy

    # ---------------------------------------------------------------- inputs
    def _arm(self, arm: int) -> None:
        if not 0 <= int(arm) < self.n_arms:
            raise ModelInputError(f"arm index {arm} out of range (0..{self.n_arms - 1})")

    def _context(self, contexts: ArrayLike) -> FloatArray:
        x = as_finite_array(contexts, "context", ndim=1)
        if x.shape != (self.config.n_features,) or np.any(np.abs(x) > 1e150):
            raise ModelInputError(
                f"context must be {self.config.n_features} finite numbers of magnitude <= 1e150"
            )
        return x

    def _features(self, features: ArrayLike, ndim: int) -> FloatArray:
        w = as_finite_array(features, "arm features", ndim=ndim)
        if w.shape[-1] != self.config.n_arm_features or np.any(np.abs(w) > 1e150):
            raise ModelInputError(
                f"arm features must be {self.config.n_arm_features} finite numbers of "
                "magnitude <= 1e150"
            )
        return w
