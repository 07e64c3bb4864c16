"""The store a plan is played on: each item's shelf by age and its orders on their way, each
day played on the exact simulator (``perishable.step``) with the given demand, and the totals.
Used by the in-process experiments and by the count forecaster's held-out choice of its
distribution (``count_choice``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from caldec.models.inventory.perishable import DayOutcome, step
from caldec.models.inventory.replenishment import Replenishment


class Store:
    """``play`` one day's orders: they join the pipeline (or, with a lead time of 1, arrive
    tomorrow), the day is played with ``rules.issuing`` and the store's own ``rng``."""

    def __init__(self, n_items: int, rules: Replenishment, rng: np.random.Generator) -> None:
        self.rules, self.rng = rules, rng
        self.inventory = np.zeros((n_items, rules.shelf_life))
        self.pipeline = np.zeros((n_items, rules.pipeline_length))
        self.totals = {"shipped": 0.0, "wasted": 0.0, "stockouts": 0.0, "demand": 0.0}
        self.trace: dict[str, list[Any]] = {"orders": [], "inventory": []}

    def play(self, orders: np.ndarray[Any, Any], demand: np.ndarray[Any, Any]) -> DayOutcome:
        self.trace["inventory"].append(self.inventory.sum(axis=1).tolist())
        self.trace["orders"].append(orders.tolist())
        if self.rules.pipeline_length:
            arriving = self.pipeline[:, 0].copy()
            self.pipeline = np.concatenate([self.pipeline[:, 1:], orders[:, None]], axis=1)
        else:
            arriving = orders
        out = step(self.inventory, arriving, demand, self.rng, issuing=self.rules.issuing)
        self.inventory = out.inventory
        self.totals["shipped"] += float(orders.sum())
        self.totals["wasted"] += float(out.waste.sum())
        self.totals["stockouts"] += float(out.stockouts.sum())
        self.totals["demand"] += float(demand.sum())
        return out

    def metrics(self) -> dict[str, float]:
        """The totals, the reward (minus the cost at the rules' unit costs) and percentages."""
        t, rules = self.totals, self.rules
        cost = rules.waste_cost * t["wasted"] + rules.stockout_cost * t["stockouts"]
        return {
            **t,
            "reward": -cost,
            "waste_percent": 100 * t["wasted"] / max(t["shipped"], 1.0),
            "stockout_percent": 100 * t["stockouts"] / max(t["demand"], 1.0),
        }
