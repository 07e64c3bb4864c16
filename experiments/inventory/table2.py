"""Table 2 in process: every item walks the test period day by day, the store simulated exactly
(random or FIFO issuing, seeded as the HTTP replay seeds it), the historical sales as demand;
planners: calibrated MPC, uncalibrated MPC and the 1.5 x E[D] heuristic.

With ``refit_every`` the calibrated planner also refits its per-day-ahead recalibrators every
that many days on the held-out outcomes it has seen so far, with the server's own rule
(``models.inventory.recalibration.refit_recalibrators``: a hashed calibration set, a hashed
evaluation part, accepted only when no worse): the refitting arm, Algorithm 1 iterated. The
paper's arms never refit.
"""

from __future__ import annotations

import copy
import datetime as dt
import time
from typing import Any

import numpy as np
from rich.progress import Progress

from caldec.experiments.inventory.store import Store, run_result
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.inventory.features import design
from caldec.models.inventory.forecaster import DemandForecaster
from caldec.models.inventory.planner import (
    ItemToPlan,
    PlannerConfig,
    demand_moments,
    heuristic_order,
    plan_orders,
)
from caldec.models.inventory.recalibration import (
    LoggedOrder,
    RefitConfig,
    RefitNotPossible,
    is_calibration_order,
    refit_recalibrators,
)
from caldec.models.inventory.replenishment import PAPER_RULES, Replenishment

PLANNERS = ("calibrated", "uncalibrated", "heuristic")
CALIBRATION_FRACTION = 0.2  # the server's default share of orders kept to calibrate


def run_planner(
    panel: SalesPanel,
    forecaster: DemandForecaster,
    planner: str,
    seed: int,
    items: int | None = None,
    config: PlannerConfig | None = None,
    rules: Replenishment = PAPER_RULES,
    calendar: Calendar = PAPER,
    refit_every: int = 0,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Shipped (units ordered), waste and stock-outs summed over items and test days."""
    config = config or PlannerConfig()
    forecaster = copy.deepcopy(forecaster) if refit_every else forecaster  # refits stay here
    x, _, _ = design(panel.demand, panel.dates, forecaster.scale, config.horizon)
    days = np.flatnonzero(calendar.test_days(panel.dates))
    n_items = items or len(panel.items)
    rng = np.random.default_rng([seed, 3])
    store = Store(n_items, rules, np.random.default_rng(seed))  # as the HTTP replay's store
    inventory, pipeline = store.inventory, store.pipeline
    started = time.perf_counter()
    logged: list[LoggedOrder] = []
    refits: list[dict[str, Any]] = []
    name = planner + ("-refit" if refit_every else "")
    task = (
        progress.add_task(f"{name} seed {seed} (in process)", total=days.size) if progress else None
    )
    for n, day in enumerate(days):
        if refit_every and n and n % refit_every == 0:
            refits.append(_refit(forecaster, logged, panel.dates[day].date()))
        loc, scale, recal = forecaster.forecast(
            x[day - 1, :n_items],
            np.arange(n_items),
            seed=int(day) + 1000 * seed,
            calibrated=planner == "calibrated",
        )
        if planner == "heuristic":
            mean, _ = demand_moments(loc, scale)  # never negative
            orders = np.array(
                [heuristic_order(inventory[i], mean[i], 1.5, rules, pipeline[i])
                 for i in range(n_items)], dtype=np.float64,
            )  # fmt: skip
        else:
            problems = [
                ItemToPlan(inventory[i], loc[i], scale[i], rng, recal, rules, pipeline[i])
                for i in range(n_items)
            ]
            orders = np.array([p.order for p in plan_orders(problems, config)], dtype=np.float64)
        demand = np.round(panel.demand[day, :n_items])
        store.play(orders, demand)
        inventory, pipeline = store.inventory, store.pipeline
        if refit_every:
            date = panel.dates[day].date()
            logged.extend(_logged(panel, n_items, date, loc, scale, demand, seed))
        if progress is not None and task is not None:
            progress.advance(task)
    parameters = {"refit_every": refit_every, "refits": refits, "in_process": True}
    return run_result(name, seed, n_items, int(days.size), store, calendar, started, parameters)


def _logged(
    panel: SalesPanel,
    n_items: int,
    date: dt.date,
    loc: np.ndarray[Any, Any],
    scale: np.ndarray[Any, Any],
    demand: np.ndarray[Any, Any],
    seed: int,
) -> list[LoggedOrder]:
    """The day's orders as the server would log them (event ids hashed into the calibration
    set as the server hashes them)."""
    out = []
    for i in range(n_items):
        event = f"inproc-s{seed}-{panel.items[i]}-{date}"
        out.append(
            LoggedOrder(event, str(panel.items[i]), None, date, loc[i].tolist(), scale[i].tolist(),
                        is_calibration_order(event, CALIBRATION_FRACTION), float(demand[i]))
        )  # fmt: skip
    return out


def _refit(
    forecaster: DemandForecaster, logged: list[LoggedOrder], today: dt.date
) -> dict[str, Any]:
    """Refit on the orders logged before ``today`` (what the store has seen), as the server's
    refit does; the record says which orders those were."""
    serving = list(forecaster.model.recalibrators_)
    seen = {"day": str(today), "orders": len(logged), "newest": str(max(o.day for o in logged))}
    try:
        outcome = refit_recalibrators(logged, serving, RefitConfig())
    except RefitNotPossible as exc:
        return {**seen, "accepted": False, "detail": str(exc)}
    if outcome.accepted:
        forecaster.model.recalibrators_ = list(outcome.recalibrators)
    keep = ("accepted", "calibration_error_before", "calibration_error_after")
    return {**seen, **{k: outcome.metrics[k] for k in keep}}
