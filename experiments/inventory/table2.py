"""Table 2 in process: every item walks the test period day by day, the store simulated exactly
(random issuing), the historical sales as demand; planners: calibrated MPC, uncalibrated MPC and
the 1.5 x E[D] heuristic. (The HTTP replay of the same walk is the next step of issue 4.)"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from models.datasets.favorita import PAPER, Calendar, SalesPanel
from models.inventory.features import design
from models.inventory.forecaster import DemandForecaster
from models.inventory.perishable import DEFAULT_SHELF_LIFE, step
from models.inventory.planner import PlannerConfig, demand_moments, heuristic_order, plan_order

PLANNERS = ("calibrated", "uncalibrated", "heuristic")


@dataclass(frozen=True)
class Totals:
    shipped: float
    wasted: float
    stockouts: float

    @property
    def reward(self) -> float:
        return -(self.wasted + self.stockouts)


def run_planner(
    panel: SalesPanel,
    forecaster: DemandForecaster,
    planner: str,
    seed: int,
    items: int | None = None,
    config: PlannerConfig | None = None,
    shelf_life: int = DEFAULT_SHELF_LIFE,
    calendar: Calendar = PAPER,
) -> dict[str, Any]:
    """Shipped (units ordered), waste and stock-outs summed over items and test days."""
    config = config or PlannerConfig()
    x, _, _ = design(panel.demand, panel.dates, forecaster.scale, config.horizon)
    days = np.flatnonzero(calendar.test_days(panel.dates))
    n_items = items or len(panel.items)
    rng = np.random.default_rng(seed)
    store_rng = np.random.default_rng(seed + 10_000)
    inventory = np.zeros((n_items, shelf_life))
    shipped = wasted = stockouts = 0.0
    for day in days:
        mean, std, recal = forecaster.forecast(
            x[day - 1, :n_items],
            np.arange(n_items),
            seed=int(day),
            calibrated=planner == "calibrated",
        )
        orders = np.zeros(n_items)
        for i in range(n_items):
            if planner == "heuristic":
                expected, _ = demand_moments(mean[i, :2], std[i, :2])  # never negative
                orders[i] = heuristic_order(inventory[i], expected)
            else:
                orders[i] = plan_order(inventory[i], mean[i], std[i], rng, config, recal).order
        out = step(inventory, orders, np.round(panel.demand[day, :n_items]), store_rng)
        inventory = out.inventory
        shipped += float(orders.sum())
        wasted += float(out.waste.sum())
        stockouts += float(out.stockouts.sum())
    totals = Totals(shipped, wasted, stockouts)
    return {
        "planner": planner,
        "seed": seed,
        "items": n_items,
        "days": int(days.size),
        "shipped": shipped,
        "wasted": wasted,
        "stockouts": stockouts,
        "reward": totals.reward,
    }
