"""The planner's rollout, compiled: the expected cost of many order sequences for many items.

For every item ``b``, candidate sequence ``c`` and demand sample ``s`` the shelf is played
``H`` days with the cheap model of ``models.inventory.perishable`` (``proportional`` issuing,
random issuing's expectation, or ``fifo``), and the value of a candidate is minus its mean cost
over the samples: common random numbers, the same samples for every candidate of an item.

Two shortcuts make it cheap, and neither changes a value: the days before the first order can
arrive do not depend on the candidate, and the day it arrives depends only on the first order,
so they are computed once per distinct first order (at most a few hundred) instead of once per
candidate. The loops run over samples innermost so that LLVM vectorises them (numba).

[ours] numba's default threading layer must not be entered by two threads at once (uvicorn's
thread pool would), so every call takes ``_KERNEL_LOCK``; a call uses every core already.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from numba import njit, prange
from numpy.typing import ArrayLike, NDArray

from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import step
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

F32 = NDArray[np.float32]
_KERNEL_LOCK = threading.Lock()
_CHUNK = 64  # candidates per parallel task
_LEVEL_BLOCK = 256  # first orders whose shared states are held at once (memory: 256 x L x S)


@njit(fastmath=True, cache=True, inline="always")
def _day(ages: Any, acc: Any, demand: Any, waste_cost: Any, stockout_cost: Any, fifo: bool) -> None:
    """One day on ``ages`` ``(L, S)`` in place, its cost added to ``acc``; ``ages[L - 1]`` is
    left for the next arrival."""
    n_ages, n_samples = ages.shape
    scratch = np.zeros(n_samples, np.float32)
    if fifo:
        for s in range(n_samples):
            scratch[s] = demand[s]
        for age in range(n_ages):
            for s in range(n_samples):
                sold = min(ages[age, s], scratch[s])
                ages[age, s] -= sold
                scratch[s] -= sold
        for s in range(n_samples):
            acc[s] += waste_cost * ages[0, s] + stockout_cost * scratch[s]
        for age in range(n_ages - 1):
            for s in range(n_samples):
                ages[age, s] = ages[age + 1, s]
    else:
        for age in range(n_ages):
            for s in range(n_samples):
                scratch[s] += ages[age, s]
        for s in range(n_samples):
            total = scratch[s]
            d = demand[s]
            kept = max(total - d, np.float32(0.0)) / max(total, np.float32(1e-30))
            acc[s] += waste_cost * ages[0, s] * kept + stockout_cost * max(
                d - total, np.float32(0.0)
            )
            scratch[s] = kept
        for age in range(n_ages - 1):
            for s in range(n_samples):
                ages[age, s] = ages[age + 1, s] * scratch[s]


@njit(fastmath=True, cache=True, inline="always")
def _mean(acc: Any, n_samples: int) -> Any:  # pragma: no cover - compiled
    """The mean of a scenario's costs over its samples (float32, as the kernels sum)."""
    total = np.float32(0.0)
    for s in range(n_samples):
        total += acc[s]
    return total / n_samples


@njit(parallel=True, fastmath=True, cache=True)
def _kernel(
    on_hand: Any,  # (B, L)
    pipeline: Any,  # (B, P)
    orders: Any,  # (B, n, H), each item's candidates sorted by their first order
    levels: Any,  # (B, K): the distinct first orders of each item, ascending, padded
    n_levels: Any,  # (B,): how many of them each item has
    level_start: Any,  # (B, K + 1): where each level's candidates begin in the sorted order
    demands: Any,  # (B, H, S)
    waste_cost: Any,  # (B,)
    stockout_cost: Any,  # (B,)
    fifo: bool,
    out: Any,  # (B, n), in the sorted order
) -> None:
    n_samples = demands.shape[2]
    n_ages = on_hand.shape[1]
    horizon = orders.shape[2]
    lead = pipeline.shape[1]
    for b in range(orders.shape[0]):  # one item, and one block of levels, at a time
        for lo in range(0, n_levels[b], _LEVEL_BLOCK):
            hi = min(lo + _LEVEL_BLOCK, n_levels[b])
            base = np.empty((hi - lo, n_ages, n_samples), np.float32)
            base_cost = np.empty((hi - lo, n_samples), np.float32)
            for k in prange(hi - lo):
                ages = np.empty((n_ages, n_samples), np.float32)
                acc = np.zeros(n_samples, np.float32)
                for age in range(n_ages):
                    for s in range(n_samples):
                        ages[age, s] = on_hand[b, age]
                for d in range(min(lead + 1, horizon)):
                    _day(ages, acc, demands[b, d], waste_cost[b], stockout_cost[b], fifo)
                    arriving = pipeline[b, d] if d < lead else levels[b, lo + k]
                    for s in range(n_samples):
                        ages[n_ages - 1, s] = arriving
                if lead + 1 < horizon:
                    _day(ages, acc, demands[b, lead + 1], waste_cost[b], stockout_cost[b], fifo)
                base[k] = ages
                base_cost[k] = acc
            first_c, last_c = level_start[b, lo], level_start[b, hi]
            n_chunks = (last_c - first_c + _CHUNK - 1) // _CHUNK
            for chunk in prange(n_chunks):
                start = first_c + chunk * _CHUNK
                ages = np.empty((n_ages, n_samples), np.float32)
                acc = np.empty(n_samples, np.float32)
                k = lo
                for c in range(start, min(start + _CHUNK, last_c)):
                    while level_start[b, k + 1] <= c:
                        k += 1
                    ages[:, :] = base[k - lo]
                    acc[:] = base_cost[k - lo]
                    for d in range(lead + 2, horizon):
                        arriving = orders[b, c, d - lead - 1]
                        for s in range(n_samples):
                            ages[n_ages - 1, s] = arriving
                        _day(ages, acc, demands[b, d], waste_cost[b], stockout_cost[b], fifo)
                    out[b, c] = -_mean(acc, n_samples)


def rollout_values(
    on_hand: ArrayLike,
    pipeline: ArrayLike,
    orders: ArrayLike,
    demands: ArrayLike,
    waste_cost: ArrayLike = 1.0,
    stockout_cost: ArrayLike = 1.0,
    issuing: str = "proportional",
) -> FloatArray:
    """Minus the mean cost over the demand samples of every candidate: ``(B, n)``.

    ``on_hand`` is ``(B, L)`` (units expiring in 1..L days), ``pipeline`` ``(B, lead - 1)``
    (``pipeline[:, 0]`` arrives tomorrow), ``orders`` ``(B, n, H)``, ``demands`` ``(B, S, H)``;
    the costs are scalars or ``(B,)``. The order placed on day ``h`` arrives on day
    ``h + lead``; orders that arrive after the horizon change nothing.
    """
    q0 = as_finite_array(on_hand, "inventory", ndim=2)
    a = as_finite_array(orders, "orders", ndim=3)
    d = as_finite_array(demands, "demands", ndim=3)
    p = np.asarray(pipeline, dtype=np.float64)
    if p.ndim != 2 or not np.all(np.isfinite(p)):
        raise ModelInputError("pipeline must be a finite (B, lead - 1) array")
    n_items = q0.shape[0]
    if a.shape[0] != n_items or d.shape[0] != n_items or p.shape[0] != n_items:
        raise ModelInputError("inventory, pipeline, orders and demands must list the same items")
    if a.shape[2] != d.shape[2]:
        raise ModelInputError("orders and demands must cover the same horizon")
    for name, value in (("inventory", q0), ("pipeline", p), ("orders", a), ("demands", d)):
        if np.any(value < 0):
            raise ModelInputError(f"{name} must be non-negative")
    if issuing not in ("proportional", "fifo"):
        raise ModelInputError(f"a rollout issues 'proportional' or 'fifo', not {issuing!r}")
    costs = [
        np.broadcast_to(np.asarray(c, dtype=np.float32), (n_items,))
        for c in (waste_cost, stockout_cost)
    ]
    # each item's candidates sorted by their first order, so that one level's are contiguous
    sort = np.argsort(a[:, :, 0], axis=1, kind="stable")
    a = np.take_along_axis(a, sort[:, :, None], axis=1)
    distinct = [np.unique(row, return_counts=True) for row in a[:, :, 0]]
    width = max(len(u) for u, _ in distinct)
    levels = np.zeros((n_items, width), dtype=np.float32)
    counts = np.array([len(u) for u, _ in distinct], dtype=np.int64)
    level_start = np.zeros((n_items, width + 1), dtype=np.int64)
    for b, (u, n) in enumerate(distinct):
        levels[b, : len(u)] = u
        level_start[b, 1 : len(u) + 1] = np.cumsum(n)
        level_start[b, len(u) + 1 :] = a.shape[1]
    out = np.empty((n_items, a.shape[1]), dtype=np.float32)
    with _KERNEL_LOCK:
        _kernel(
            np.ascontiguousarray(q0, dtype=np.float32),
            np.ascontiguousarray(p, dtype=np.float32),
            np.ascontiguousarray(a, dtype=np.float32),
            levels,
            counts,
            level_start,
            np.ascontiguousarray(d.transpose(0, 2, 1), dtype=np.float32),
            np.ascontiguousarray(costs[0]),
            np.ascontiguousarray(costs[1]),
            issuing == "fifo",
            out,
        )
    values = np.empty_like(out, dtype=np.float64)
    np.put_along_axis(values, sort, out.astype(np.float64), axis=1)
    return values


def warm_up() -> None:
    """Compile (or load the cached compilation of) the kernel now, not on the first order."""
    rollout_values(np.zeros((1, 2)), np.zeros((1, 0)), np.zeros((1, 2, 2)), np.zeros((1, 2, 2)))


def sequence_outcomes(
    on_hand: ArrayLike,
    pipeline: ArrayLike,
    sequence: ArrayLike,
    demands: ArrayLike,
    issuing: str = "proportional",
) -> tuple[FloatArray, FloatArray]:
    """Waste and stock-outs ``(S, H)`` of one order sequence under each demand sample, played
    with the same model as ``rollout_values`` (for a what-if's distribution of costs)."""
    q = np.broadcast_to(
        as_finite_array(on_hand, "inventory", ndim=1), (np.shape(demands)[0], np.size(on_hand))
    )
    queue = [float(v) for v in np.asarray(pipeline, dtype=np.float64).ravel()]
    orders = as_finite_array(sequence, "sequence", ndim=1)
    d = as_finite_array(demands, "demands", ndim=2)
    if orders.size != d.shape[1]:
        raise ModelInputError("the sequence and the demands must cover the same horizon")
    waste, stockouts = [], []
    for h in range(d.shape[1]):
        queue.append(float(orders[h]))
        out = step(q, queue.pop(0), d[:, h], issuing=issuing)  # type: ignore[arg-type]
        q = out.inventory
        waste.append(out.waste)
        stockouts.append(out.stockouts)
    return np.stack(waste, -1), np.stack(stockouts, -1)
