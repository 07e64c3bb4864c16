"""[ours] MPC over order-up-to policies: each candidate is a closed-loop rule played on every
demand scenario, not a fixed order sequence.

A candidate is ``(k, a0)``: on each day ``h`` of the horizon the rule projects the shelf through
the days before the order arrives with the forecast mean (as ``planner.heuristic_order`` does),
and orders up to ``k`` x the forecast mean of the arrival day, rounded to a feasible order; on
day 0 it orders ``a0`` instead when ``a0 >= 0``. The rule sees each scenario's own shelf, so a
scenario that sold little orders little the next day: the recourse a store has, which a random
order sequence lacks (a sequence must be right for every scenario at once, and its first order
is chosen with whatever continuations the draw gave it).

The search has two stages on the same demand scenarios (common random numbers): the best factor
``k`` on a grid (the paper's heuristic is ``k = 1.5``, so it is one of the candidates), then the
best first order ``a0`` over the feasible orders with that rule as the continuation. The value
of a candidate is minus its mean cost over the scenarios and the horizon, as in
``models.inventory.rollout`` (the same day model, compiled).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit, prange

from caldec.models.inventory.perishable import step
from caldec.models.inventory.rollout import _KERNEL_LOCK, _day, _mean
from caldec.models.types import FloatArray

FACTORS = np.round(np.arange(0.0, 4.0001, 0.05), 2)  # stage 1's grid of k
MAX_FIRST_ORDERS = 400  # stage 2 scores at most this many first orders (evenly spread)


@njit(fastmath=True, cache=True, inline="always")
def _feasible(raw: Any, case_pack: Any, smallest: Any) -> Any:
    packs = np.ceil(raw / case_pack) * case_pack
    if packs <= 0:
        return np.float32(0.0)
    return np.float32(max(packs, smallest))


# numba's cache checks this file only: an edit to rollout._day (inlined here) needs this file
# touched too; tests/models/inventory/test_policy_search.py compares the two kernels
@njit(parallel=True, fastmath=True, cache=True)
def _policy_kernel(
    on_hand: Any,  # (B, L)
    pipeline: Any,  # (B, P)
    means: Any,  # (B, H + P + 1): the forecast mean the rule projects and targets with
    demands: Any,  # (B, H, S)
    factors: Any,  # (B, C)
    first: Any,  # (B, C): day 0's order, or -1 to follow the rule
    waste_cost: Any,  # (B,)
    stockout_cost: Any,  # (B,)
    case_pack: Any,  # (B,)
    smallest: Any,  # (B,)
    fifo: bool,
    out: Any,  # (B, C)
) -> None:
    n_items, n_candidates = factors.shape
    n_ages = on_hand.shape[1]
    lag = pipeline.shape[1]
    horizon, n_samples = demands.shape[1], demands.shape[2]
    for task in prange(n_items * n_candidates):
        b, c = task // n_candidates, task % n_candidates
        ages = np.empty((n_ages, n_samples), np.float32)
        guess = np.empty((n_ages, n_samples), np.float32)
        pipe = np.empty((lag + 1, n_samples), np.float32)
        acc = np.zeros(n_samples, np.float32)
        sink = np.zeros(n_samples, np.float32)
        flat = np.empty(n_samples, np.float32)
        order = np.empty(n_samples, np.float32)
        for age in range(n_ages):
            for s in range(n_samples):
                ages[age, s] = on_hand[b, age]
        for j in range(lag):
            for s in range(n_samples):
                pipe[j, s] = pipeline[b, j]
        for h in range(horizon):
            if h == 0 and first[b, c] >= 0:
                for s in range(n_samples):
                    order[s] = first[b, c]
            else:
                guess[:, :] = ages
                for j in range(lag + 1):
                    for s in range(n_samples):
                        flat[s] = means[b, h + j]
                    _day(guess, sink, flat, 0.0, 0.0, fifo)
                    for s in range(n_samples):
                        guess[n_ages - 1, s] = pipe[j, s] if j < lag else 0.0
                target = factors[b, c] * means[b, h + lag + 1]
                for s in range(n_samples):
                    left = np.float32(0.0)
                    for age in range(n_ages - 1):
                        left += guess[age, s]
                    raw = np.float32(np.rint(max(target - left, np.float32(0.0))))
                    order[s] = _feasible(raw, case_pack[b], smallest[b])
            for s in range(n_samples):
                pipe[lag, s] = order[s]
            _day(ages, acc, demands[b, h], waste_cost[b], stockout_cost[b], fifo)
            for s in range(n_samples):
                ages[n_ages - 1, s] = pipe[0, s]
            for j in range(lag):
                for s in range(n_samples):
                    pipe[j, s] = pipe[j + 1, s]
        out[b, c] = -_mean(acc, n_samples)


def policy_values(
    on_hand: FloatArray,
    pipeline: FloatArray,
    means: FloatArray,
    demands: FloatArray,
    factors: FloatArray,
    first: FloatArray,
    waste_cost: FloatArray,
    stockout_cost: FloatArray,
    case_pack: FloatArray,
    smallest: FloatArray,
    issuing: str,
) -> FloatArray:
    """Minus the mean cost of every ``(factors[b, c], first[b, c])`` rule: ``(B, C)``.

    ``on_hand`` ``(B, L)``, ``pipeline`` ``(B, lead - 1)``, ``means`` ``(B, H)`` (held at the
    last day beyond it), ``demands`` ``(B, S, H)``; the rest are ``(B,)`` per item.
    """
    n_items, horizon = means.shape
    lag = pipeline.shape[1]
    ahead = np.concatenate([means, np.repeat(means[:, -1:], lag + 1, axis=1)], axis=1)
    out = np.empty(factors.shape, dtype=np.float32)
    f32 = np.float32
    with _KERNEL_LOCK:
        _policy_kernel(
            np.ascontiguousarray(on_hand, dtype=f32),
            np.ascontiguousarray(pipeline, dtype=f32).reshape(n_items, lag),
            np.ascontiguousarray(ahead, dtype=f32),
            np.ascontiguousarray(np.transpose(demands, (0, 2, 1)), dtype=f32),
            np.ascontiguousarray(factors, dtype=f32),
            np.ascontiguousarray(first, dtype=f32),
            np.ascontiguousarray(waste_cost, dtype=f32),
            np.ascontiguousarray(stockout_cost, dtype=f32),
            np.ascontiguousarray(case_pack, dtype=f32),
            np.ascontiguousarray(smallest, dtype=f32),
            issuing == "fifo",
            out,
        )
    return out.astype(np.float64)


def warm_up() -> None:
    """Compile (or load the cached compilation of) both planner kernels and the count
    scenarios' quantile kernel now."""
    from caldec.models.inventory.count_distribution import quantiles_per_distribution
    from caldec.models.inventory.rollout import warm_up as rollout_warm_up

    rollout_warm_up()
    quantiles_per_distribution(np.full((1, 2), 0.5), np.ones(1), np.ones(1))
    one = np.ones(1)
    policy_values(
        np.zeros((1, 2)), np.zeros((1, 0)), np.ones((1, 2)), np.ones((1, 2, 2)), one[:, None],
        -one[:, None], one, one, one, one, "proportional",
    )  # fmt: skip


def policy_path(
    on_hand: FloatArray,
    pipeline: FloatArray,
    means: FloatArray,
    factor: float,
    first: float,
    feasible: Any,
    issuing: str,
) -> FloatArray:
    """The orders the rule places over the horizon if every day's demand is its mean (what an
    order's logged ``sequence`` shows; the rule itself reacts to the demand that comes)."""
    q = np.asarray(on_hand, dtype=np.float64)
    queue = [float(v) for v in pipeline]
    horizon = means.size
    ahead = np.concatenate([means, np.repeat(means[-1:], len(queue) + 1)])
    orders = []
    for h in range(horizon):
        if h == 0:
            order = first
        else:
            guess = q
            for j, arriving in enumerate([*queue, 0.0]):
                guess = step(guess, arriving, ahead[h + j], issuing=issuing).inventory  # type: ignore[arg-type]
            left = float(np.asarray(guess)[:-1].sum())
            order = float(feasible(max(0, round(factor * ahead[h + len(queue) + 1] - left))))
        orders.append(order)
        queue.append(order)
        q = step(q, queue.pop(0), means[h], issuing=issuing).inventory  # type: ignore[arg-type]
    return np.asarray(orders, dtype=np.float64)


def policy_outcomes(
    on_hand: FloatArray,
    pipeline: FloatArray,
    demands: FloatArray,
    factor: float,
    first: float,
    feasible: Any,
    issuing: str,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(waste, stockouts, orders)``, each ``(S, H)``: the rule played on every demand path
    of ``demands`` ``(S, H)`` as the kernel plays it, in float64 (a what-if's distribution)."""
    n_samples, horizon = demands.shape
    means = demands.mean(axis=0)
    ahead = np.concatenate([means, np.repeat(means[-1:], len(pipeline) + 1)])
    q = np.tile(np.asarray(on_hand, dtype=np.float64), (n_samples, 1))
    queue = [np.full(n_samples, float(v)) for v in pipeline]
    waste, stockouts, orders = [], [], []
    for h in range(horizon):
        if h == 0:
            order = np.full(n_samples, float(first))
        else:
            guess = q
            for j, arriving in enumerate([*queue, np.zeros(n_samples)]):
                guess = step(guess, arriving, ahead[h + j], issuing=issuing).inventory  # type: ignore[arg-type]
            left = guess[:, :-1].sum(axis=1)
            raw = np.rint(np.maximum(factor * ahead[h + len(queue) + 1] - left, 0.0))
            order = np.asarray(feasible(raw), dtype=np.float64)
        orders.append(order)
        queue.append(order)
        out = step(q, queue.pop(0), demands[:, h], issuing=issuing)  # type: ignore[arg-type]
        q = out.inventory
        waste.append(out.waste)
        stockouts.append(out.stockouts)
    return np.stack(waste, -1), np.stack(stockouts, -1), np.stack(orders, -1)
