"""Optimisers over action sequences that maximise any objective callable (mbrl-lib's pattern).

They know nothing of models: the caller passes ``objective(candidates) -> values``, with
candidates of shape ``(n, horizon)`` and one value each, and gets back the best sequence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.errors import ModelInputError

FloatArray = NDArray[np.float64]
Objective = Callable[[FloatArray], FloatArray]


@dataclass(frozen=True)
class PlanResult:
    best: FloatArray  # (horizon,)
    value: float


def random_shooting(
    objective: Objective,
    low: float,
    high: float,
    horizon: int,
    n_candidates: int,
    rng: np.random.Generator,
    integer: bool = True,
) -> PlanResult:
    """Evaluate ``n_candidates`` uniform random sequences in ``[low, high]``; keep the best.

    >>> r = random_shooting(lambda c: -np.abs(c - 3).sum(axis=1), 0, 6, 2, 500,
    ...                     np.random.default_rng(0))
    >>> r.best.tolist()
    [3.0, 3.0]
    """
    if n_candidates < 1 or horizon < 1 or high < low:
        raise ModelInputError("need n_candidates >= 1, horizon >= 1 and high >= low")
    if integer:
        candidates = rng.integers(
            int(np.floor(low)), int(np.floor(high)) + 1, size=(n_candidates, horizon)
        ).astype(np.float64)
    else:
        candidates = rng.uniform(low, high, size=(n_candidates, horizon))
    values = np.asarray(objective(candidates), dtype=np.float64)
    if values.shape != (n_candidates,):
        raise ModelInputError(f"objective must return shape ({n_candidates},)")
    best = int(np.argmax(values))
    return PlanResult(candidates[best], float(values[best]))


def cem(
    objective: Objective,
    low: float,
    high: float,
    horizon: int,
    rng: np.random.Generator,
    population: int = 400,
    elites: int = 40,
    iterations: int = 5,
    alpha: float = 0.1,
    integer: bool = True,
) -> PlanResult:
    """Cross-entropy method: refit a truncated Gaussian to the elites ``iterations`` times.

    >>> r = cem(lambda c: -((c - 2.5) ** 2).sum(axis=1), 0, 10, 3, np.random.default_rng(0),
    ...         integer=False)
    >>> bool(np.all(np.abs(r.best - 2.5) < 0.3))
    True
    """
    if not 0 < elites <= population:
        raise ModelInputError("need 0 < elites <= population")
    mean = np.full(horizon, (low + high) / 2.0)
    var = np.full(horizon, ((high - low) / 4.0) ** 2)
    best, best_value = mean.copy(), -np.inf
    for _ in range(iterations):
        samples = np.clip(
            mean + np.sqrt(var) * rng.standard_normal((population, horizon)), low, high
        )
        if integer:
            samples = np.round(samples)
        values = np.asarray(objective(samples), dtype=np.float64)
        order = np.argsort(values)[::-1][:elites]
        if values[order[0]] > best_value:
            best, best_value = samples[order[0]].copy(), float(values[order[0]])
        elite = samples[order]
        mean = alpha * mean + (1 - alpha) * elite.mean(axis=0)
        var = alpha * var + (1 - alpha) * elite.var(axis=0)
    return PlanResult(best, best_value)
