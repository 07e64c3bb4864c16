"""The perishable-inventory MDP of the paper's section 6.2.1 (docs/paper-notes.md, section 4),
vectorised.

State: ``q`` of shape ``(..., L)``, ``q[..., l]`` the units that expire in ``l + 1`` days. One day:

1. demand ``D`` arrives; ``sales = min(t, D)`` with ``t = sum_l q_l``; ``stockouts = D - sales``;
2. the sold units are drawn at random from all units in stock, whatever their age (the paper's;
   ``issuing="fifo"`` sells the oldest first instead);
3. the shelf lives of the units left drop by one; those that reach 0 are thrown away (waste);
4. the order placed that day arrives with shelf life ``L`` before the next state.

The reward is ``-(waste + stockouts)`` in units (Table 2). ``issuing="random"`` draws the ages of
the sold units exactly (sequential hypergeometric draws); ``issuing="proportional"`` takes their
expectation, ``sales * q_l / t``, in real numbers: the cheap model a planner can roll out in bulk.
``issuing="fifo"`` is deterministic: the oldest units go first (a shelf rotated by the staff).
[ours] ``L`` is a per-item parameter; ``DEFAULT_SHELF_LIFE`` is 3 days. It must be shorter than
the planner's 5-day horizon for the planner to see any waste from its own orders: an order
arrives the next day and expires ``L`` days later (see docs/table2, where L = 5 shows the
resulting end effect).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

Issuing = Literal["random", "proportional", "fifo"]

DEFAULT_SHELF_LIFE = 3


@dataclass(frozen=True)
class DayOutcome:
    """What one day did: the next state and the day's sales, waste and stock-outs."""

    inventory: NDArray[np.float64]
    sales: FloatArray
    waste: FloatArray
    stockouts: FloatArray

    @property
    def reward(self) -> FloatArray:
        return -(self.waste + self.stockouts)


def _sold_by_age_random(
    q: NDArray[np.int64], sales: NDArray[np.int64], rng: np.random.Generator
) -> NDArray[np.int64]:
    """Ages of ``sales`` units drawn without replacement from the units in ``q``."""
    sold = np.zeros_like(q)
    remaining_units = q.sum(axis=-1)
    remaining_sales = sales.copy()
    for age in range(q.shape[-1] - 1):
        good = q[..., age]
        take = rng.hypergeometric(good, remaining_units - good, remaining_sales)
        sold[..., age] = take
        remaining_units = remaining_units - good
        remaining_sales = remaining_sales - take
    sold[..., -1] = remaining_sales
    return sold


def step(
    inventory: ArrayLike,
    order: ArrayLike,
    demand: ArrayLike,
    rng: np.random.Generator | None = None,
    issuing: Issuing = "random",
) -> DayOutcome:
    """Advance every trajectory by one day (shapes broadcast: ``inventory`` is ``(..., L)``).

    >>> day = step([[2, 3]], [4], [4], np.random.default_rng(0))
    >>> day.sales.tolist(), day.stockouts.tolist(), day.inventory[..., -1].tolist()
    ([4.0], [0.0], [4.0])
    """
    q = np.asarray(inventory, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] < 1:
        raise ModelInputError("inventory must have a last axis of length L >= 1")
    d = np.asarray(demand, dtype=np.float64)
    a = np.asarray(order, dtype=np.float64)
    for name, value in (("inventory", q), ("order", a), ("demand", d)):
        if not np.all(np.isfinite(value)) or np.any(value < 0):
            raise ModelInputError(f"{name} must be finite and non-negative")
    total = q.sum(axis=-1)
    sales = np.minimum(total, d)
    if issuing == "random":
        if rng is None:
            raise ModelInputError("random issuing needs an rng")
        if not (np.all(q == np.round(q)) and np.all(d == np.round(d))):
            raise ModelInputError("random issuing needs whole units")
        shape = np.broadcast_shapes(q.shape[:-1], sales.shape)
        qi = np.broadcast_to(q, (*shape, q.shape[-1])).astype(np.int64)
        sold = _sold_by_age_random(qi, np.broadcast_to(sales, shape).astype(np.int64), rng)
        left = (qi - sold).astype(np.float64)
    elif issuing == "proportional":
        with np.errstate(invalid="ignore", divide="ignore"):  # the share of each age kept
            kept = np.where(total > 0, np.maximum(total - d, 0.0) / total, 0.0)
        left = q * kept[..., None]
    elif issuing == "fifo":
        older = np.cumsum(q, axis=-1) - q  # the units older than each age
        sold_fifo = np.clip(sales[..., None] - older, 0.0, q)
        left = q - sold_fifo
    else:
        raise ModelInputError(f"unknown issuing {issuing!r}")
    waste = left[..., 0]
    arrived = np.broadcast_to(a, waste.shape)[..., None]
    next_q = np.concatenate([left[..., 1:], arrived], axis=-1)
    return DayOutcome(
        next_q,
        np.broadcast_to(sales, waste.shape).astype(np.float64),
        waste,
        np.broadcast_to(d - sales, waste.shape).astype(np.float64),
    )


def simulate(
    inventory: ArrayLike,
    orders: ArrayLike,
    demands: ArrayLike,
    rng: np.random.Generator | None = None,
    issuing: Issuing = "random",
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Roll ``H`` days: ``orders`` and ``demands`` have the days on their last axis.

    Returns the final inventory and the per-day ``(sales, waste, stockouts)``, each ``(..., H)``.
    """
    q = np.asarray(inventory, dtype=np.float64)
    a = np.asarray(orders, dtype=np.float64)
    d = np.asarray(demands, dtype=np.float64)
    horizon = d.shape[-1]
    if a.shape[-1] != horizon:
        raise ModelInputError("orders and demands must cover the same days")
    sales, waste, stockouts = [], [], []
    for day in range(horizon):
        out = step(q, a[..., day], d[..., day], rng, issuing)
        q = out.inventory
        sales.append(out.sales)
        waste.append(out.waste)
        stockouts.append(out.stockouts)
    return q, np.stack(sales, -1), np.stack(waste, -1), np.stack(stockouts, -1)
