"""The oracle arm of Table 2, a diagnostic: the same MPC planner given the *true* demand
distribution of the synthetic files (``models.datasets.favorita_synth.true_demand``) instead of
a forecast, in process (the server has no oracle to serve).

The store is played exactly as ``experiments.inventory.replay`` plays it (same demand, same
issuing draws for the same seed), so its row compares with the HTTP arms': what is left between
the oracle and the calibrated planner is the forecast's fault, not the planner's.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import numpy as np
from rich.progress import Progress

from caldec.experiments.inventory.store import Store, run_result
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.datasets.favorita_synth import TrueDemand
from caldec.models.inventory.planner import ItemToPlan, PlannerConfig, plan_orders
from caldec.models.inventory.replenishment import Replenishment


def oracle_run(
    panel: SalesPanel,
    truth: TrueDemand,
    seed: int,
    rules: Replenishment,
    config: PlannerConfig | None = None,
    calendar: Calendar = PAPER,
    progress: Progress | None = None,
) -> dict[str, Any]:
    config = config or PlannerConfig()
    days = np.flatnonzero(calendar.test_days(panel.dates))
    where = truth.dates.get_indexer(panel.dates)
    if np.any(where[days] < 0):
        raise ValueError("the generator's dates do not cover the test period")
    last = truth.dates.size - 1  # [ours] days ahead past the files' end repeat their last day
    n_items = len(panel.items)
    store = Store(n_items, rules, np.random.default_rng(seed))
    planner_rng = np.random.default_rng([seed, 7])
    task = progress.add_task(f"oracle seed {seed}", total=days.size) if progress else None
    started = time.perf_counter()
    for day in days:
        ahead = np.minimum(where[day] + np.arange(config.horizon), last)
        problems = []
        for i in range(n_items):
            samples = truth.sample(int(panel.items[i]), ahead, config.n_samples, planner_rng)
            mean = samples.mean(axis=0)
            problems.append(
                ItemToPlan(
                    store.inventory[i],
                    mean,
                    samples.std(axis=0),
                    planner_rng,
                    None,
                    rules,
                    store.pipeline[i],
                    samples,
                )  # fmt: skip
            )
        orders = np.array([p.order for p in plan_orders(problems, config)], dtype=np.float64)
        store.play(orders, np.round(panel.demand[day]))
        if progress is not None and task is not None:
            progress.advance(task)
    parameters = {"refit_every": 0, "planner": asdict(config)}
    return run_result("oracle", seed, n_items, int(days.size), store, calendar, started, parameters)
