"""Like-for-like planners on the count forecaster (``models.inventory.count_forecaster``), in
process: every arm plays the same store (``experiments.inventory.store``) on the same demand with
the same issuing draws for a seed, and every forecast arm is given the same forecast mean.

Arms:
- ``calibrated``: MPC on scenarios from the served distribution, through the served
  recalibrators, over the days ahead as the artifact's ``scenarios`` says (the Gaussian copula of
  the measured error correlation, or independent days);
- ``calibrated-independent``: the same marginals with the days ahead drawn independently;
- ``calibrated-refit``: ``calibrated`` whose recalibrators are refit every ``REFIT_EVERY`` days
  on the outcomes of the last ``WINDOW`` days the store has seen (what a server receives through
  ``/webhooks/sales``), each served only if it beats the identity on the newest quarter of them
  (``count_guard.guarded_recalibrators``), Algorithm 1 iterated;
- ``uncalibrated``: MPC on the model's own Poisson, days independent;
- ``heuristic``: order up to 1.5 x the forecast mean (the paper's baseline, given this forecast);
- ``heuristic-true-mean`` and ``oracle`` (synthetic files only): the heuristic given the true
  mean, and MPC given the true distribution.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import numpy as np
from rich.progress import Progress

from caldec import __version__
from caldec.experiments.inventory.store import Store
from caldec.models.calibration.metrics import calibration_error
from caldec.models.datasets.favorita import Calendar, SalesPanel
from caldec.models.datasets.favorita_synth import TrueDemand
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_choice import mpc_orders
from caldec.models.inventory.count_features import HISTORY
from caldec.models.inventory.count_forecaster import CountForecaster, panel_rows
from caldec.models.inventory.count_guard import guarded_recalibrators
from caldec.models.inventory.planner import PlannerConfig, heuristic_order
from caldec.models.inventory.replenishment import Replenishment

FORECAST_ARMS = (
    "calibrated", "calibrated-refit", "calibrated-independent", "uncalibrated", "heuristic",
)  # fmt: skip
REFIT_EVERY, WINDOW = 7, 56  # [ours] days
TRUTH_ARMS = ("oracle", "heuristic-true-mean")


def test_order_days(panel: SalesPanel, calendar: Calendar) -> np.ndarray[Any, Any]:
    days = np.flatnonzero(calendar.test_days(panel.dates))
    return days[days >= HISTORY]


class _Truth:
    """The synthetic files' true demand of the panel's series, by panel day."""

    def __init__(self, truth: TrueDemand, panel: SalesPanel, horizon: int) -> None:
        self.truth, self.panel, self.horizon = truth, panel, horizon
        self.where = truth.dates.get_indexer(panel.dates)
        if np.any(self.where < 0):
            raise ValueError("the generator's dates do not cover the panel")

    def ahead(self, day: int) -> np.ndarray[Any, Any]:
        last = self.truth.dates.size - 1
        return np.asarray(np.minimum(self.where[day] + np.arange(self.horizon), last))

    def mean(self, k: int, day: int) -> np.ndarray[Any, Any]:
        item = int(np.flatnonzero(self.truth.item_nbr == self.panel.items[k])[0])
        means = self.truth.mean[:, self.ahead(day), item]
        if self.panel.stores is not None:
            return np.asarray(means[self.panel.stores[k] - 1])
        return np.asarray(means.sum(axis=0))

    def sample(self, k: int, day: int, n: int, rng: np.random.Generator) -> np.ndarray[Any, Any]:
        store = None if self.panel.stores is None else self.panel.stores[k]
        return self.truth.sample(int(self.panel.items[k]), self.ahead(day), n, rng, store=store)


def run_count_arm(
    arm: str,
    seed: int,
    panel: SalesPanel,
    known: KnownAhead,
    model: CountForecaster,
    rules: Replenishment,
    calendar: Calendar,
    config: PlannerConfig | None = None,
    truth: TrueDemand | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """One arm's play of the test days for one seed; the row ``results.json`` holds."""
    config = config or PlannerConfig()
    if arm not in FORECAST_ARMS + TRUTH_ARMS:
        raise ValueError(f"unknown arm {arm!r}; known: {', '.join(FORECAST_ARMS + TRUTH_ARMS)}")
    oracle = _Truth(truth, panel, config.horizon) if truth is not None else None
    if arm in TRUTH_ARMS and oracle is None:
        raise ValueError(f"the {arm} arm needs the synthetic files' true demand")
    days = test_order_days(panel, calendar)
    n_series, horizon = len(panel.items), config.horizon
    store = Store(n_series, rules, np.random.default_rng(seed))
    planner_rng = np.random.default_rng([seed, 7])
    pit_rng = np.random.default_rng([seed, 11])
    task = progress.add_task(f"{arm} seed {seed}", total=days.size) if progress else None
    started = time.perf_counter()
    x, y, _, k, _ = panel_rows(panel, known, model.info, days, horizon)
    level = model.level_factors(panel, known, days).ravel()
    mu_all, size_all = model.forecast(x, k, level)  # (days * series, H): no shelf state needed
    mu_all = mu_all.reshape(days.size, n_series, horizon)
    size_all = size_all.reshape(days.size, n_series, horizon)
    target = (y * model.info.scale[k]).reshape(days.size, n_series, horizon)
    served = list(model.recalibrators)
    recal_pits: list[np.ndarray[Any, Any]] = []
    refits = []
    for j, day in enumerate(days):
        if arm == "calibrated-refit" and j and j % REFIT_EVERY == 0:
            fresh = _refit(model, mu_all, size_all, target, j, horizon, pit_rng)
            if fresh is not None:
                served = fresh[0]
                refits.append({"day": str(panel.dates[day].date()), "per_day_ahead": fresh[1]})
        mu, size = mu_all[j], size_all[j]
        orders = np.zeros(n_series)
        if arm in ("heuristic", "heuristic-true-mean"):
            for s in range(n_series):
                means = mu[s] if arm == "heuristic" or oracle is None else oracle.mean(s, day)
                orders[s] = heuristic_order(
                    store.inventory[s], means, config.heuristic_factor, rules, store.pipeline[s]
                )
        else:

            def paths(
                s: int, mu: Any = mu, size: Any = size, day: int = day, r: Any = served
            ) -> Any:
                if arm == "oracle" and oracle is not None:
                    return oracle.sample(s, day, config.n_samples, planner_rng)
                if arm == "uncalibrated":
                    return nb.sample_paths(mu[s], nb.POISSON, config.n_samples, planner_rng)
                corr = None if arm == "calibrated-independent" else model.correlation
                return nb.sample_paths(mu[s], size[s], config.n_samples, planner_rng, corr, r)

            orders = mpc_orders(store, paths, config, planner_rng)
        if arm.startswith("calibrated") and np.all(np.isfinite(target[j])):
            p = model.pit(target[j], mu, size, pit_rng, "served")
            recal_pits.append(nb.recalibrated_pits(p, served))
        store.play(orders, np.round(panel.demand[day]))
        if progress is not None and task is not None:
            progress.advance(task)
    extra: dict[str, Any] = {}
    if recal_pits:
        pits = np.concatenate(recal_pits)
        extra["forecast"] = {
            "eq2": [calibration_error(pits[:, h]) for h in range(horizon)],
            "above_q95": [float(np.mean(pits[:, h] > 0.95)) for h in range(horizon)],
            "refits": refits,
        }
    return {
        "planner": arm,
        "seed": seed,
        "items": n_series,
        "days": int(days.size),
        "metrics": store.metrics(),
        "parameters": {
            "recipe": model.recipe,
            "rules": asdict(rules),
            "shelf_life": rules.shelf_life,
            "calendar": asdict(calendar),
            "planner": asdict(config),
            "by": "store" if panel.stores is not None else "item",
        },
        "wall_seconds": time.perf_counter() - started,
        "version": __version__,
        **extra,
    }


def _refit(
    model: CountForecaster,
    mu: np.ndarray[Any, Any],
    size: np.ndarray[Any, Any],
    target: np.ndarray[Any, Any],
    today: int,
    horizon: int,
    rng: np.random.Generator,
) -> tuple[list[Any], list[dict[str, Any]]] | None:
    """The recalibrators refit on the forecasts of the last ``WINDOW`` order days whose every day
    ahead has been seen by ``today`` (positions in the test days); ``None`` (keep the serving
    ones) while fewer than 4 such days exist."""
    last = today - horizon  # its targets end the day before today
    first = max(0, last - WINDOW + 1)
    if last - first < 3:
        return None
    span = slice(first, last + 1)
    n_series = mu.shape[1]
    pit = model.pit(
        target[span].reshape(-1, horizon), mu[span].reshape(-1, horizon),
        size[span].reshape(-1, horizon), rng, "served",
    )  # fmt: skip
    days = np.repeat(np.arange(first, last + 1), n_series)
    served, report = guarded_recalibrators(pit, days, model.config.check_fraction)
    return served, report
