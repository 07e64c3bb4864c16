"""MPC for perishable inventory (paper section 6.2.1): random shooting over order sequences,
each scored by its expected reward under Monte Carlo demand samples, and the 1.5 x E[D] heuristic.

Defaults are the paper's: 5,000 random sequences over a 5-day horizon, 300 demand samples. The
same demand samples score every candidate (common random numbers), and the rollout uses the
simulator's expected (proportional) issuing in float32 so that one decision takes tens of
milliseconds. The first day's outcome is the same for every candidate (an order arrives only
before the next day), so it is computed once. [ours] Orders are drawn from
``0..ceil(max_order_factor * max forecast mean)``; demand samples are rounded and clipped at 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import norm

from models.calibration.recalibrators import Recalibrator
from models.errors import ModelInputError
from models.inventory.perishable import step
from models.planning import Objective, cem, random_shooting
from models.types import FloatArray
from models.validation import as_finite_array


@dataclass(frozen=True)
class PlannerConfig:
    """The paper's random shooting by default; ``optimizer="cem"`` refines a Gaussian over
    order sequences instead (``models.planning.cem``), scoring ``cem_population`` per round."""

    n_candidates: int = 5000
    horizon: int = 5
    n_samples: int = 300
    max_order_factor: float = 3.0
    heuristic_factor: float = 1.5
    optimizer: Literal["random_shooting", "cem"] = "random_shooting"
    cem_population: int = 500
    cem_elites: int = 50
    cem_iterations: int = 5


@dataclass(frozen=True)
class OrderPlan:
    order: int
    sequence: FloatArray
    expected_reward: float


def rollout_value(inventory: ArrayLike, orders: ArrayLike, demands: ArrayLike) -> FloatArray:
    """Mean over demand samples of the total reward ``-(waste + stockouts)`` of each sequence.

    ``inventory`` is ``(L,)``, ``orders`` ``(n, H)``, ``demands`` ``(S, H)``; returns ``(n,)``.
    """
    q0 = as_finite_array(inventory, "inventory", ndim=1).astype(np.float32)
    a = as_finite_array(orders, "orders", ndim=2).astype(np.float32)
    d = as_finite_array(demands, "demands", ndim=2).astype(np.float32)
    if a.shape[1] != d.shape[1]:
        raise ModelInputError("orders and demands must cover the same horizon")
    n_samples = d.shape[0]
    ages: list[NDArray[np.float32]] = [np.full(n_samples, v, dtype=np.float32) for v in q0]
    value: NDArray[np.float32] = np.zeros(n_samples, dtype=np.float32)
    for day in range(d.shape[1]):
        demand = d[:, day]
        total = ages[0].copy()
        for units in ages[1:]:
            total = total + units
        with np.errstate(divide="ignore", invalid="ignore"):
            kept = np.where(total > 0, np.maximum(total - demand, 0) / total, 0).astype(np.float32)
        value = value - (ages[0] * kept + np.maximum(demand - total, 0))
        ages = [units * kept for units in ages[1:]] + [a[:, day : day + 1]]
    if value.ndim == 1:  # a one-day horizon: no order matters, every candidate ties
        return np.full(a.shape[0], float(value.mean()))
    means: FloatArray = value.mean(axis=-1).astype(np.float64)
    return means


def demand_samples(
    mean: ArrayLike,
    std: ArrayLike,
    n_samples: int,
    rng: np.random.Generator,
    recalibrators: Sequence[Recalibrator | None] | None = None,
    clip: float = 1e-6,
) -> FloatArray:
    """``(S, H)`` demand paths: ``F_h^-1(R_h^-1(u))`` per day ahead (or ``F_h^-1(u)``), rounded."""
    mu = as_finite_array(mean, "mean", ndim=1)
    sd = as_finite_array(std, "std", ndim=1)
    if mu.shape != sd.shape or np.any(sd < 0):
        raise ModelInputError("mean and std must match and std must be non-negative")
    u = rng.uniform(size=(n_samples, mu.size))
    if recalibrators is not None:
        if len(recalibrators) != mu.size:
            raise ModelInputError("one recalibrator (or None) per day ahead")
        for h, recal in enumerate(recalibrators):
            if recal is not None:
                u[:, h] = recal.inverse(u[:, h])
    z = norm.ppf(np.clip(u, clip, 1 - clip))
    return np.asarray(np.maximum(np.round(mu + sd * z), 0.0), dtype=np.float64)


def demand_moments(loc: ArrayLike, scale: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Mean and standard deviation of ``max(X, 0)``, ``X ~ N(loc, scale^2)``: the forecast
    demand that ``demand_samples`` draws (before rounding to units).

    [ours] The network's Gaussian puts mass below zero for slow items, and demand cannot be
    negative. The forecast is that Gaussian *censored* at 0 (its mass below 0 is a day without
    demand), which is what the planner samples; not truncated, which would move that mass onto
    the positive days. Its mean ``loc * Phi(a) + scale * phi(a)``, ``a = loc / scale``, is never
    negative and is ``loc`` for a forecast well above 0.

    >>> [round(float(v), 4) for v in demand_moments([-1.0, 0.0, 50.0], [1.0, 1.0, 1.0])[0]]
    [0.0833, 0.3989, 50.0]
    """
    mu = as_finite_array(loc, "loc")
    sd = as_finite_array(scale, "scale")
    if mu.shape != sd.shape or np.any(sd < 0):
        raise ModelInputError("loc and scale must match and scale must be non-negative")
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(sd > 0, mu / np.where(sd > 0, sd, 1.0), np.sign(mu) * np.inf)
    cdf, pdf = norm.cdf(a), norm.pdf(a)
    mean = np.where(sd > 0, mu * cdf + sd * pdf, np.maximum(mu, 0.0))
    second = np.where(sd > 0, (mu * mu + sd * sd) * cdf + mu * sd * pdf, np.maximum(mu, 0.0) ** 2)
    std = np.sqrt(np.maximum(second - mean * mean, 0.0))
    return np.asarray(np.maximum(mean, 0.0), dtype=np.float64), np.asarray(std, dtype=np.float64)


def inventory_objective(inventory: ArrayLike, demands: ArrayLike) -> Objective:
    def objective(candidates: FloatArray) -> FloatArray:
        return rollout_value(inventory, candidates, demands)

    return objective


def plan_order(
    inventory: ArrayLike,
    mean: ArrayLike,
    std: ArrayLike,
    rng: np.random.Generator,
    config: PlannerConfig = PlannerConfig(),
    recalibrators: Sequence[Recalibrator | None] | None = None,
) -> OrderPlan:
    """The first order of the best of ``n_candidates`` random order sequences."""
    mu = as_finite_array(mean, "mean", ndim=1)
    if mu.size != config.horizon:
        raise ModelInputError(f"forecast must cover the {config.horizon}-day horizon")
    demands = demand_samples(mu, std, config.n_samples, rng, recalibrators)
    high = max(1, math.ceil(config.max_order_factor * float(mu.max())))
    objective = inventory_objective(inventory, demands)
    if config.optimizer == "cem":
        result = cem(
            objective,
            0,
            high,
            config.horizon,
            rng,
            population=config.cem_population,
            elites=config.cem_elites,
            iterations=config.cem_iterations,
        )
    else:
        result = random_shooting(objective, 0, high, config.horizon, config.n_candidates, rng)
    return OrderPlan(int(result.best[0]), result.best, result.value)


def heuristic_order(
    inventory: ArrayLike, mean_today: float, mean_tomorrow: float, factor: float = 1.5
) -> int:
    """Order up to ``factor * E[D]`` of tomorrow (the paper's baseline).

    [ours] What is left for tomorrow is today's stock after today's expected demand and spoilage
    (proportional issuing); the order tops it up to ``factor * E[D_tomorrow]``.

    >>> heuristic_order([0, 0, 0], 10.0, 10.0)
    15
    """
    after = step(
        np.asarray(inventory, dtype=np.float64), 0.0, mean_today, issuing="proportional"
    ).inventory
    left = float(np.asarray(after)[..., :-1].sum())
    return max(0, int(round(factor * mean_tomorrow - left)))
