"""Optimisers over action sequences that maximise any objective callable (mbrl-lib's pattern).

They know nothing of models: the caller passes ``objective(candidates) -> values``, with
candidates of shape ``(n, horizon)`` and one value each, and gets back the best sequence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

Objective = Callable[[FloatArray], FloatArray]


@dataclass(frozen=True)
class PlanResult:
    best: FloatArray  # (horizon, *action_shape)
    value: float
    mean: FloatArray | None = None  # CEM's final sampling mean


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
    low: float | FloatArray,
    high: float | FloatArray,
    horizon: int,
    rng: np.random.Generator,
    population: int = 400,
    elites: int = 40,
    iterations: int = 5,
    alpha: float = 0.1,
    integer: bool = True,
    *,
    action_shape: tuple[int, ...] = (),
    init_mean: FloatArray | None = None,
    bounded_variance: bool = False,
) -> PlanResult:
    """Cross-entropy method: refit a Gaussian to the elites ``iterations`` times.

    Candidates have shape ``(population, horizon, *action_shape)``; ``low`` and ``high`` are
    scalars or arrays that broadcast to ``(horizon, *action_shape)``. ``init_mean`` warm-starts
    the search (PETS shifts the last solution by one step). With ``bounded_variance`` the
    sampling variance is capped at ``min(var, (d_low / 2)^2, (d_high / 2)^2)``, where ``d`` is
    the mean's distance to each bound, as in the PETS code's CEM (Chua et al., 2018).
    ``PlanResult.best`` is the best candidate seen; ``PlanResult.mean`` the final mean.

    >>> r = cem(lambda c: -((c - 2.5) ** 2).sum(axis=1), 0, 10, 3, np.random.default_rng(0),
    ...         integer=False)
    >>> bool(np.all(np.abs(r.best - 2.5) < 0.3))
    True
    >>> r = cem(lambda c: -((c - 0.5) ** 2).sum(axis=(1, 2)), -1.0, 1.0, 4,
    ...         np.random.default_rng(0), 100, 10, 5, integer=False, action_shape=(2,),
    ...         bounded_variance=True)
    >>> r.mean.shape, bool(np.all(np.abs(r.mean - 0.5) < 0.2))
    ((4, 2), True)
    """
    if not 0 < elites <= population:
        raise ModelInputError("need 0 < elites <= population")
    if horizon < 1 or iterations < 1:
        raise ModelInputError("need horizon >= 1 and iterations >= 1")
    shape = (horizon, *action_shape)
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), shape)
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), shape)
    if np.any(hi < lo):
        raise ModelInputError("need high >= low")
    if init_mean is None:
        mean = (lo + hi) / 2.0
    else:
        mean = np.clip(np.asarray(init_mean, dtype=np.float64), lo, hi)
        if mean.shape != shape:
            raise ModelInputError(f"init_mean must have shape {shape}")
    var = ((hi - lo) / 4.0) ** 2
    best, best_value = mean.copy(), -np.inf
    for _ in range(iterations):
        sample_var = var
        if bounded_variance:
            sample_var = np.minimum(var, np.minimum((mean - lo) / 2.0, (hi - mean) / 2.0) ** 2)
        noise = rng.standard_normal((population, *shape))
        samples = np.clip(mean + np.sqrt(sample_var) * noise, lo, hi)
        if integer:
            samples = np.round(samples)
        values = np.asarray(objective(samples), dtype=np.float64)
        if values.shape != (population,):
            raise ModelInputError(f"objective must return shape ({population},)")
        order = np.argsort(values)[::-1][:elites]
        if values[order[0]] > best_value:
            best, best_value = samples[order[0]].copy(), float(values[order[0]])
        elite = samples[order]
        mean = alpha * mean + (1 - alpha) * elite.mean(axis=0)
        var = alpha * var + (1 - alpha) * elite.var(axis=0)
    return PlanResult(best, best_value, mean)
