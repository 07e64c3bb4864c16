"""The reward model ``q(x, a)`` that the direct method and doubly robust lean on.

One ridge regression with an intercept per action, cross-fitted (Chernozhukov et al., 2018, and
OBP's ``RegressionModel.fit_predict(n_folds=...)``): the rows are split into ``n_folds`` folds
and each fold's ``q`` comes from regressions fit on the other folds, so no round's estimate uses
its own reward. An action with fewer than ``min_rows`` rows in the training folds is predicted
by the training folds' mean reward.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array


def _features(contexts: ArrayLike, n: int, n_actions: int) -> FloatArray:
    """``(n, d)`` shared by every action, or ``(n, K, d)`` one row per action."""
    x = np.asarray(contexts, dtype=np.float64)
    if x.ndim not in (2, 3) or x.shape[0] != n or (x.ndim == 3 and x.shape[1] != n_actions):
        raise ModelInputError(f"contexts must be ({n}, d) or ({n}, {n_actions}, d)")
    if not np.all(np.isfinite(x)):
        raise ModelInputError("contexts must contain only finite values")
    return x


def _fit(x: FloatArray, y: FloatArray, ridge: float) -> FloatArray:
    """Ridge coefficients with an unpenalised intercept (last entry)."""
    xm, ym = x.mean(axis=0), y.mean()
    xc = x - xm
    d = x.shape[1]
    beta = np.linalg.solve(xc.T @ xc + ridge * np.eye(d), xc.T @ (y - ym))
    return np.append(beta, ym - xm @ beta)


def cross_fitted_rewards(
    contexts: ArrayLike,
    actions: ArrayLike,
    rewards: ArrayLike,
    n_actions: int,
    *,
    n_folds: int = 2,
    ridge: float = 1.0,
    min_rows: int = 5,
    rng: np.random.Generator | None = None,
) -> FloatArray:
    """``q (n, K)``: every action's estimated expected reward at every round, cross-fitted."""
    a = np.asarray(actions, dtype=np.int64)
    r = as_finite_array(rewards, "rewards", ndim=1)
    n = a.shape[0]
    x = _features(contexts, n, n_actions)
    if n_folds < 2 or n < n_folds:
        raise ModelInputError("n_folds must be at least 2 and at most the number of rounds")
    generator = rng if rng is not None else np.random.default_rng(0)
    fold = generator.permutation(n) % n_folds
    q = np.empty((n, n_actions))
    for k in range(n_folds):
        train, test = fold != k, fold == k
        fallback = float(r[train].mean())
        for action in range(n_actions):
            rows = train & (a == action)
            xa = x[test] if x.ndim == 2 else x[test, action]
            if int(rows.sum()) < min_rows:
                q[test, action] = fallback
                continue
            xt = x[rows] if x.ndim == 2 else x[rows, action]
            coef = _fit(xt, r[rows], ridge)
            q[test, action] = xa @ coef[:-1] + coef[-1]
    return q
