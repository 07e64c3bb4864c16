"""MPC for perishable inventory (paper section 6.2.1): random shooting over order sequences,
each scored by its expected reward under Monte Carlo demand samples, and the 1.5 x E[D] heuristic.

Defaults are the paper's: 5,000 random sequences over a 5-day horizon, 300 demand samples. The
same demand samples score every candidate of an item (common random numbers); the rollout
(``models.inventory.rollout``, compiled) plays random issuing's expectation (or FIFO) in float32.
[ours] Orders are drawn from the feasible orders (``Replenishment``: case packs, minimum order)
in ``0..ceil(max_order_factor * max forecast mean)``; demand samples are rounded and clipped at 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import norm

from caldec.models.calibration.recalibrators import Recalibrator
from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import step
from caldec.models.inventory.policy_search import (
    FACTORS,
    MAX_FIRST_ORDERS,
    policy_path,
    policy_values,
)
from caldec.models.inventory.replenishment import PAPER_RULES, Replenishment
from caldec.models.inventory.rollout import rollout_values
from caldec.models.planning import cem
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

OPTIMIZERS = ("random_shooting", "cem", "policy", "combined")


@dataclass(frozen=True)
class PlannerConfig:
    """The paper's random shooting by default; ``optimizer="cem"`` refines a Gaussian over
    order sequences instead (``models.planning.cem``), scoring ``cem_population`` per round;
    ``optimizer="policy"`` searches closed-loop order-up-to rules (``models.inventory.
    policy_search``), which ignores ``n_candidates``; ``optimizer="combined"`` plays both
    random shooting's sequences and the policy search's rules on the same scenarios and takes
    the first order of whichever scores better (``plan_orders``)."""

    n_candidates: int = 5000
    horizon: int = 5
    n_samples: int = 300
    max_order_factor: float = 3.0
    heuristic_factor: float = 1.5
    optimizer: Literal["random_shooting", "cem", "policy", "combined"] = "random_shooting"
    cem_population: int = 500
    cem_elites: int = 50
    cem_iterations: int = 5

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ModelInputError(
                f"optimizer must be one of {', '.join(OPTIMIZERS)}, not {self.optimizer!r}"
            )


@dataclass(frozen=True)
class OrderPlan:
    order: int
    sequence: FloatArray
    expected_reward: float


def rollout_value(inventory: ArrayLike, orders: ArrayLike, demands: ArrayLike) -> FloatArray:
    """Mean over demand samples of the total reward ``-(waste + stockouts)`` of each sequence,
    the paper's setting (``models.inventory.rollout.rollout_values`` for one item).

    ``inventory`` is ``(L,)``, ``orders`` ``(n, H)``, ``demands`` ``(S, H)``; returns ``(n,)``.
    """
    q0 = as_finite_array(inventory, "inventory", ndim=1)
    a = as_finite_array(orders, "orders", ndim=2)
    d = as_finite_array(demands, "demands", ndim=2)
    if a.shape[1] != d.shape[1]:
        raise ModelInputError("orders and demands must cover the same horizon")
    values: FloatArray = rollout_values(q0[None], np.zeros((1, 0)), a[None], d[None])[0]
    return values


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


@dataclass(frozen=True)
class ItemToPlan:
    """One item's planning problem: its shelf (``inventory`` ``(L,)``, ``pipeline``
    ``(lead - 1,)``), the Gaussian forecast ``N(loc, scale^2)`` per day ahead (censored at 0 when
    sampled), the recalibrators to sample with, its rules and its own seeded generator."""

    inventory: FloatArray
    loc: FloatArray
    scale: FloatArray
    rng: np.random.Generator
    recalibrators: Sequence[Recalibrator | None] | None = None
    rules: Replenishment = PAPER_RULES
    pipeline: FloatArray = field(default_factory=lambda: np.zeros(0))
    samples: FloatArray | None = None  # demand paths (S, H) to plan on instead of the forecast's


def check_item(item: ItemToPlan, config: PlannerConfig) -> None:
    if np.size(item.loc) != config.horizon:
        raise ModelInputError(f"forecast must cover the {config.horizon}-day horizon")
    if np.size(item.inventory) != item.rules.shelf_life:
        raise ModelInputError(f"inventory must list {item.rules.shelf_life} ages")
    if np.size(item.pipeline) != item.rules.pipeline_length:
        raise ModelInputError(f"the pipeline must list {item.rules.pipeline_length} orders")
    if item.rules.lead_time >= config.horizon:
        raise ModelInputError(
            f"a lead time of {item.rules.lead_time} days leaves no day of the "
            f"{config.horizon}-day horizon on which the order is on the shelf"
        )


MAX_ORDER = 1e9  # [ours] the largest order a planner considers (a request's unit bound)


def order_range(item: ItemToPlan, demands: FloatArray, config: PlannerConfig) -> float:
    """[ours] Orders are searched from 0 to ``max_order_factor`` x the largest forecast mean, or
    to the largest day's 99th percentile of demand if that is higher (a slow item's Gaussian
    may sit below 0 with a long tail above it), at most ``MAX_ORDER``."""
    tail = float(np.max(np.percentile(demands, 99, axis=0))) if demands.size else 0.0
    high = max(1.0, config.max_order_factor * float(np.max(item.loc)), tail)
    return min(float(math.ceil(high)), MAX_ORDER)


def draw_candidates(item: ItemToPlan, demands: FloatArray, config: PlannerConfig) -> FloatArray:
    """``(n_candidates, horizon)`` feasible order sequences, uniform over the feasible orders."""
    n_levels = item.rules.n_levels(order_range(item, demands, config))
    pick = item.rng.integers(0, n_levels, size=(config.n_candidates, config.horizon))
    return item.rules.level(pick)


def plan_orders(
    items: Sequence[ItemToPlan], config: PlannerConfig = PlannerConfig()
) -> list[OrderPlan]:
    """The first order of the best plan for every item, vectorised across items; each item's
    draws come from its own generator, so its plan does not depend on the others in the batch.

    [ours] ``combined``: an open-loop sequence must suit every scenario at once, a rule reacts to
    each scenario's shelf but orders by one formula; both are policies scored on the same
    scenarios (the same day model and costs), so the better score is the better plan there. On
    ties the sequence (the paper's) is kept."""
    for item in items:
        check_item(item, config)
    demands = [
        i.samples
        if i.samples is not None
        else demand_samples(i.loc, i.scale, config.n_samples, i.rng, i.recalibrators)
        for i in items
    ]
    if config.optimizer == "cem":
        return [_plan_cem(item, d, config) for item, d in zip(items, demands, strict=True)]
    if config.optimizer == "policy":
        return plan_policies(items, demands, config)
    shooting = _plan_shooting(items, demands, config)
    combined = config.optimizer == "combined"
    return plan_policies(items, demands, config, shooting) if combined else shooting


def _plan_shooting(
    items: Sequence[ItemToPlan], demands: list[FloatArray], config: PlannerConfig
) -> list[OrderPlan]:
    """The paper's random shooting: each item draws its candidates from its own generator (after
    its demand samples), and items that share a shelf life, lead time and issuing are rolled out
    in one compiled call."""
    candidates = [draw_candidates(i, d, config) for i, d in zip(items, demands, strict=True)]
    groups = _groups(items)
    plans: list[OrderPlan | None] = [None] * len(items)
    for (_, _, issuing), members in groups.items():
        values = rollout_values(
            np.stack([items[k].inventory for k in members]),
            np.stack([items[k].pipeline for k in members]),
            np.stack([candidates[k] for k in members]),
            np.stack([demands[k] for k in members]),
            [items[k].rules.waste_cost for k in members],
            [items[k].rules.stockout_cost for k in members],
            issuing,
        )
        for row, k in enumerate(members):
            best = int(np.argmax(values[row]))
            sequence = candidates[k][best]
            plans[k] = OrderPlan(int(sequence[0]), sequence, float(values[row, best]))
    return [p for p in plans if p is not None]


def _groups(items: Sequence[ItemToPlan]) -> dict[tuple[int, int, str], list[int]]:
    """Indices of the items that share a shelf life, lead time and issuing (one compiled call)."""
    groups: dict[tuple[int, int, str], list[int]] = {}
    for k, item in enumerate(items):
        key = (item.rules.shelf_life, item.rules.lead_time, item.rules.rollout_issuing)
        groups.setdefault(key, []).append(k)
    return groups


Four = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


def _policy_inputs(items: Sequence[ItemToPlan], demands: FloatArray) -> tuple[Four, Four]:
    """The per-item arrays ``policy_values`` takes for items of one shelf life, lead time and
    issuing, whose demand paths ``demands`` are ``(B, S, H)``."""
    common = (
        np.stack([i.inventory for i in items]),
        np.stack([i.pipeline for i in items]).reshape(len(items), -1),
        demands.mean(axis=1),
        demands,
    )

    def per(name: str) -> FloatArray:
        return np.array([getattr(i.rules, name) for i in items], dtype=np.float64)

    costs = (per("waste_cost"), per("stockout_cost"), per("case_pack"), per("smallest_order"))
    return common, costs


def rule_factors(items: Sequence[ItemToPlan], demands: FloatArray) -> FloatArray:
    """Stage 1 of the policy search: each item's best order-up-to factor on ``FACTORS`` for
    items that share their shelf life, lead time and issuing (``demands`` ``(B, S, H)``)."""
    common, per_item = _policy_inputs(items, demands)
    grid = np.broadcast_to(FACTORS, (len(items), FACTORS.size))
    values = policy_values(
        *common, grid, np.full(grid.shape, -1.0), *per_item, items[0].rules.rollout_issuing
    )
    return np.asarray(FACTORS[np.argmax(values, axis=1)], dtype=np.float64)


def plan_policies(
    items: Sequence[ItemToPlan],
    demands: list[FloatArray],
    config: PlannerConfig,
    keep: Sequence[OrderPlan] | None = None,
) -> list[OrderPlan]:
    """[ours] Stage 1: the best order-up-to factor (``rule_factors``); stage 2: the best first
    order with that rule as the continuation, among the rule's own first order and up to
    ``MAX_FIRST_ORDERS`` feasible orders spread over the range (``models.inventory.
    policy_search``). Where ``keep[k]`` scores at least the best rule, it is item k's plan."""
    plans: list[OrderPlan | None] = [None] * len(items) if keep is None else list(keep)
    for (_, _, issuing), members in _groups(items).items():
        its = [items[k] for k in members]
        ds = np.stack([demands[k] for k in members])
        common, per_item = _policy_inputs(its, ds)
        means = common[2]
        factor = rule_factors(its, ds)
        firsts = []
        for i, d, m, f in zip(its, ds, means, factor, strict=True):
            n = i.rules.n_levels(order_range(i, d, config))
            pick = np.unique(np.linspace(0, n - 1, min(n, MAX_FIRST_ORDERS)).round())
            own = heuristic_order(i.inventory, m, float(f), i.rules, i.pipeline)
            firsts.append(np.unique(np.append(i.rules.level(pick), own)))
        width = max(f.size for f in firsts)
        first = np.stack([np.pad(f, (0, width - f.size), mode="edge") for f in firsts])
        stage2 = policy_values(
            *common, np.repeat(factor[:, None], width, axis=1), first, *per_item, issuing
        )
        for row, k in enumerate(members):
            best = int(np.argmax(stage2[row]))
            if keep is not None and not stage2[row, best] > keep[k].expected_reward:
                continue  # the path below is the slow part: not worked out for a loser
            a0 = float(first[row, best])
            sequence = policy_path(
                its[row].inventory, its[row].pipeline, means[row], float(factor[row]), a0,
                its[row].rules.feasible, issuing,
            )  # fmt: skip
            plans[k] = OrderPlan(int(a0), sequence, float(stage2[row, best]))
    return [p for p in plans if p is not None]


def _plan_cem(item: ItemToPlan, demands: FloatArray, config: PlannerConfig) -> OrderPlan:
    rules = item.rules

    def objective(candidates: FloatArray) -> FloatArray:
        feasible = rules.feasible(candidates)
        values: FloatArray = rollout_values(
            item.inventory[None], item.pipeline[None], feasible[None], demands[None],
            rules.waste_cost, rules.stockout_cost, rules.rollout_issuing,
        )[0]  # fmt: skip
        return values

    high = float(rules.level(rules.n_levels(order_range(item, demands, config)) - 1))
    result = cem(
        objective,
        0,
        high,
        config.horizon,
        item.rng,
        population=config.cem_population,
        elites=config.cem_elites,
        iterations=config.cem_iterations,
    )
    sequence = rules.feasible(result.best)
    return OrderPlan(int(sequence[0]), sequence, result.value)


def plan_order(
    inventory: ArrayLike,
    mean: ArrayLike,
    std: ArrayLike,
    rng: np.random.Generator,
    config: PlannerConfig = PlannerConfig(),
    recalibrators: Sequence[Recalibrator | None] | None = None,
    rules: Replenishment | None = None,
    pipeline: ArrayLike = (),
) -> OrderPlan:
    """The first order of the best of ``n_candidates`` random order sequences (one item;
    ``rules`` default to the paper's with the shelf life ``inventory`` lists)."""
    q = as_finite_array(inventory, "inventory", ndim=1)
    item = ItemToPlan(
        q,
        as_finite_array(mean, "mean", ndim=1),
        as_finite_array(std, "std", ndim=1),
        rng,
        recalibrators,
        rules or replace(PAPER_RULES, shelf_life=q.size),
        np.asarray(pipeline, dtype=np.float64).ravel(),
    )
    return plan_orders([item], config)[0]


def heuristic_order(
    inventory: ArrayLike,
    means: ArrayLike,
    factor: float = 1.5,
    rules: Replenishment = PAPER_RULES,
    pipeline: ArrayLike = (),
) -> int:
    """Order up to ``factor * E[D]`` of the day the order arrives (the paper's baseline, whose
    order arrives tomorrow).

    [ours] What is left on that day is the shelf played forward through the days before it with
    their expected demand (``means[h]`` for day ``h``), the pipeline's arrivals and spoilage (the
    rollout's issuing); the order tops it up to ``factor * means[lead_time]``, rounded to a
    feasible order.

    >>> heuristic_order([0, 0, 0], [10.0, 10.0])
    15
    """
    mu = as_finite_array(means, "means", ndim=1)
    lead = rules.lead_time
    if mu.size < lead + 1:
        raise ModelInputError(f"the heuristic needs {lead + 1} days of forecast")
    q = as_finite_array(inventory, "inventory", ndim=1)
    queue = [float(v) for v in np.asarray(pipeline, dtype=np.float64).ravel()] + [0.0]
    for h in range(lead):
        q = step(q, queue[h], float(mu[h]), issuing=rules.rollout_issuing).inventory
    left = float(np.asarray(q)[..., :-1].sum())
    raw = max(0, int(round(factor * float(mu[lead]) - left)))
    return int(rules.feasible(raw))
