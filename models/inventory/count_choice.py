"""[ours] The calibrated forecast's distribution, chosen by what the planner earns with it on
held-out days.

The count forecaster can draw its calibrated scenarios from three distributions, each through
its own guarded recalibrators and copula: the negative binomial whose size a second model
predicts per forecast (``negbin``), a negative binomial with one size per day ahead
(``negbin-constant``), or the mean model's own Poisson (``poisson``). Held-out scores and the
planner disagree about them (docs/table2/count: on tuna the log score prefers ``negbin`` and the
planner ``poisson``), and the planner's reward is what a store is paid, so ``auto`` plays the
paper's planner (random shooting, or the search ``choice_optimizer`` names; ``PAPER_RULES``)
with each candidate on the newest
``check_fraction`` of the calibration days, every candidate fit on the older days only
(``count_calibration``), over the same demand and the same store draws, and keeps the one that
earns most (ties: the first). The choice is made for that planner: a server run with another
optimizer (``CALDEC_INVENTORY_OPTIMIZER``) plans on the distribution chosen for this one.

The days ahead of a scenario are drawn jointly through the copula of the measured correlation
of the forecast errors (``copula``) or independently (``independent``, an identity
correlation); ``scenarios="auto"`` plays the chosen distribution both ways on the same days and
keeps the better (ties: the copula). [ours] On tuna, whose errors are correlated (0.55-0.83),
the recalibrated Poisson earned 1.7% more with independent days than with the copula
(docs/table2/count), so this is measured too, not assumed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from caldec.models.calibration.recalibrators import Recalibrator
from caldec.models.errors import ModelInputError
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.planner import ItemToPlan, PlannerConfig, plan_orders
from caldec.models.inventory.replenishment import PAPER_RULES, Replenishment
from caldec.models.inventory.store_simulator import Store
from caldec.models.types import FloatArray

DISTRIBUTIONS = ("negbin", "negbin-constant", "poisson")
SCENARIOS = ("copula", "independent")  # the days ahead drawn jointly, or independently
MAX_SERIES = 40  # [ours] series the choice plays (evenly spread over the series' scales)


@dataclass(frozen=True)
class Candidate:
    """One distribution's calibration: its sizes ``(days, series, H)`` on the held-out days,
    its recalibrators (fit on older days) and its copula's correlation."""

    size: FloatArray
    recalibrators: Sequence[Recalibrator | None]
    correlation: FloatArray

    def drawn(self, scenarios: str) -> Candidate:
        """This candidate with its days ahead drawn as ``scenarios`` says."""
        if scenarios not in SCENARIOS:
            raise ModelInputError(f"scenarios must be one of {', '.join(SCENARIOS)}")
        if scenarios == "copula":
            return self
        return replace(self, correlation=np.eye(self.correlation.shape[0]))


def mpc_orders(
    store: Store,
    paths: Callable[[int], FloatArray],
    config: PlannerConfig,
    rng: np.random.Generator,
) -> FloatArray:
    """Each series' first order of the MPC plan on its demand scenarios ``paths(s)``
    ``(S, H)``, from the store's shelves and pipeline."""
    problems = []
    for s in range(store.inventory.shape[0]):
        p = paths(s)
        problems.append(
            ItemToPlan(
                store.inventory[s],
                p.mean(axis=0),
                p.std(axis=0),
                rng,
                None,
                store.rules,
                store.pipeline[s],
                p,
            )  # fmt: skip
        )
    return np.array([plan.order for plan in plan_orders(problems, config)], dtype=np.float64)


def planner_reward(
    mu: FloatArray,
    candidate: Candidate,
    demand: FloatArray,
    seed: int,
    rules: Replenishment = PAPER_RULES,
    config: PlannerConfig | None = None,
) -> float:
    """The reward of MPC on ``candidate``'s scenarios for forecast means ``mu`` ``(days,
    series, H)``, played day by day on a store that starts empty, against ``demand``
    ``(days, series)``."""
    config = config or PlannerConfig()
    store = Store(mu.shape[1], rules, np.random.default_rng([seed, 3]))
    rng = np.random.default_rng([seed, 4])
    for j in range(mu.shape[0]):

        def paths(s: int, j: int = j) -> FloatArray:
            return nb.sample_paths(
                mu[j, s], candidate.size[j, s], config.n_samples, rng,
                candidate.correlation, candidate.recalibrators,
            )  # fmt: skip

        store.play(mpc_orders(store, paths, config, rng), np.round(demand[j]))
    return store.metrics()["reward"]


def played_series(scale: FloatArray, limit: int = MAX_SERIES) -> np.ndarray[Any, Any]:
    """At most ``limit`` series, evenly spread over the ranks of their scales."""
    order = np.argsort(scale, kind="stable")
    if order.size <= limit:
        return np.sort(order)
    return np.sort(order[np.round(np.linspace(0, order.size - 1, limit)).astype(int)])


def choose(
    mu: FloatArray,
    candidates: Mapping[str, Candidate],
    demand: FloatArray,
    seed: int,
    config: PlannerConfig | None = None,
) -> tuple[str, dict[str, Any]]:
    """The candidate whose planner reward (``planner_reward``, the paper's planner unless
    ``config``) is highest, and the report the artifact keeps."""
    rewards = {
        name: planner_reward(mu, c, demand, seed, config=config) for name, c in candidates.items()
    }
    best = max(rewards, key=lambda name: rewards[name])  # the first of equals
    return best, {
        "chosen": best,
        "rewards": rewards,
        "days": int(mu.shape[0]),
        "series": int(mu.shape[1]),
    }
