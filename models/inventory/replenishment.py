"""How one item is replenished: shelf life, lead time, unit costs, issuing, case packs and a
minimum order. The defaults are the paper's setting (docs/paper-notes.md, section 4).

[ours] Lead time ``l`` (days): an order placed today arrives at the start of day ``l`` (``l = 1``,
the paper's: tomorrow). The orders placed on the ``l - 1`` days before today that have not
arrived yet are the *pipeline*, oldest first: ``pipeline[0]`` arrives tomorrow. They are part of
the state the planner is given. The cost of a day is ``waste_cost * waste + stockout_cost *
stockouts`` (the paper's reward is its negative with both costs 1). An order is a whole number of
case packs, and either 0 or at least ``min_order``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import DEFAULT_SHELF_LIFE
from caldec.models.types import FloatArray

StoreIssuing = Literal["random", "fifo"]


@dataclass(frozen=True)
class Replenishment:
    """One item's replenishment rules. ``issuing`` is how the store sells: ``random`` (the
    paper's; planners roll out its expectation) or ``fifo`` (oldest first, exact)."""

    shelf_life: int = DEFAULT_SHELF_LIFE
    lead_time: int = 1
    waste_cost: float = 1.0
    stockout_cost: float = 1.0
    issuing: StoreIssuing = "random"
    case_pack: int = 1
    min_order: int = 0

    def __post_init__(self) -> None:
        if self.shelf_life < 1 or self.lead_time < 1 or self.case_pack < 1 or self.min_order < 0:
            raise ModelInputError(
                "need shelf_life >= 1, lead_time >= 1, case_pack >= 1 and min_order >= 0"
            )
        if not (
            math.isfinite(self.waste_cost)
            and math.isfinite(self.stockout_cost)
            and self.waste_cost >= 0
            and self.stockout_cost >= 0
        ):
            raise ModelInputError("unit costs must be finite and non-negative")
        if self.waste_cost + self.stockout_cost <= 0:
            raise ModelInputError("at least one unit cost must be positive (else every order ties)")
        if self.issuing not in ("random", "fifo"):
            raise ModelInputError(f"unknown issuing {self.issuing!r}")

    @property
    def pipeline_length(self) -> int:
        """How many earlier orders can be on their way: ``lead_time - 1``."""
        return self.lead_time - 1

    @property
    def rollout_issuing(self) -> Literal["proportional", "fifo"]:
        """What a planner rolls out: random issuing's expectation, or FIFO itself."""
        return "fifo" if self.issuing == "fifo" else "proportional"

    @property
    def smallest_order(self) -> int:
        """The smallest order above 0: ``min_order`` rounded up to a whole case pack."""
        return max(1, math.ceil(self.min_order / self.case_pack)) * self.case_pack

    def feasible(self, quantity: ArrayLike) -> FloatArray:
        """``quantity`` rounded up to whole case packs, and up to the minimum order where it is
        above 0 (never down: a shortfall is a stock-out, an extra unit only maybe waste).

        >>> Replenishment(case_pack=6, min_order=20).feasible([0, 1, 7, 25]).tolist()
        [0.0, 24.0, 24.0, 30.0]
        """
        q = np.asarray(quantity, dtype=np.float64)
        if not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ModelInputError("order quantities must be finite and non-negative")
        packs = np.ceil(np.round(q, 9) / self.case_pack) * self.case_pack
        out: FloatArray = np.where(packs > 0, np.maximum(packs, self.smallest_order), 0.0)
        return out

    def n_levels(self, high: float) -> int:
        """How many feasible orders there are from 0 up to at least ``high`` (0 included)."""
        top = max(self.smallest_order, math.ceil(max(high, 0.0) / self.case_pack) * self.case_pack)
        return 2 + (top - self.smallest_order) // self.case_pack

    def level(self, index: ArrayLike) -> FloatArray:
        """The feasible orders of ``index`` in ``0..n_levels - 1``: 0, then the smallest order
        and whole case packs above it (no array of every level is ever built)."""
        j = np.asarray(index, dtype=np.float64)
        out: FloatArray = np.where(j > 0, self.smallest_order + (j - 1) * self.case_pack, 0.0)
        return out

    def order_levels(self, high: float) -> FloatArray:
        """Every feasible order from 0 up to at least ``high``, ascending (small ranges only)."""
        return self.level(np.arange(self.n_levels(high)))

    def cost(self, waste: ArrayLike, stockouts: ArrayLike) -> FloatArray:
        out: FloatArray = self.waste_cost * np.asarray(waste, dtype=np.float64) + (
            self.stockout_cost * np.asarray(stockouts, dtype=np.float64)
        )
        return out


PAPER_RULES = Replenishment()


def advance_pipeline(pipeline: ArrayLike, order: float) -> tuple[float, FloatArray]:
    """``(arriving tomorrow, the pipeline after today)`` once today's ``order`` is placed.

    >>> advance_pipeline([], 5.0)
    (5.0, array([], dtype=float64))
    >>> arriving, left = advance_pipeline([3.0, 4.0], 5.0)
    >>> arriving, left.tolist()
    (3.0, [4.0, 5.0])
    """
    queue = np.asarray(pipeline, dtype=np.float64).ravel()
    if queue.size == 0:
        return float(order), queue
    return float(queue[0]), np.concatenate([queue[1:], [float(order)]])
