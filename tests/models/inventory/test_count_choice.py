"""The held-out choice of the calibrated scenarios' distribution (``count_choice``): on demand
whose true distribution is known, the planner must earn most with that distribution."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_choice import Candidate, choose, planner_reward, played_series
from caldec.models.inventory.planner import PlannerConfig
from caldec.models.inventory.replenishment import Replenishment

FAST = PlannerConfig(n_candidates=800, n_samples=150)
DAYS, SERIES, H = 40, 6, 5


def _demand(size: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Means ``(days, series, H)`` known exactly and demand drawn from NB(mean, size)."""
    rng = np.random.default_rng(seed)
    level = np.array([4.0, 8.0, 15.0, 25.0, 40.0, 60.0])
    mu = np.broadcast_to(level[None, :, None], (DAYS, SERIES, H)).copy()
    demand = rng.negative_binomial(size, size / (size + mu[..., 0])).astype(np.float64)
    return mu, demand


def _candidate(size: float) -> Candidate:
    return Candidate(np.full((DAYS, SERIES, H), size), [None] * H, np.eye(H))


def test_the_true_distribution_earns_more_than_a_too_narrow_or_too_wide_one() -> None:
    mu, demand = _demand(size=3.0)  # the synthetic files' shape: variance mu + mu^2 / 3
    candidates = {
        "poisson": _candidate(nb.POISSON),
        "true": _candidate(3.0),
        "too wide": _candidate(0.3),
    }
    chosen, report = choose(mu, candidates, demand, seed=0, config=FAST)
    assert chosen == "true"
    rewards = report["rewards"]
    assert rewards["true"] > rewards["poisson"] and rewards["true"] > rewards["too wide"]
    assert report["days"] == DAYS and report["series"] == SERIES


def test_under_fifo_heavy_tailed_demand_is_planned_best_on_its_true_distribution() -> None:
    """NB(1.5) demand, FIFO issuing: the truth earns more than the Poisson. (Under random
    issuing, the paper's, it does not on this demand: docs/table2/count, fourth step.)"""
    mu, demand = _demand(size=1.5)
    fifo = Replenishment(issuing="fifo")
    true = planner_reward(mu, _candidate(1.5), demand, 0, rules=fifo, config=FAST)
    poisson = planner_reward(mu, _candidate(nb.POISSON), demand, 0, rules=fifo, config=FAST)
    assert true > poisson


def test_poisson_demand_is_planned_best_on_the_poisson() -> None:
    mu, demand = _demand(size=1e6, seed=1)  # as good as a Poisson
    candidates = {"too wide": _candidate(1.0), "poisson": _candidate(nb.POISSON)}
    assert choose(mu, candidates, demand, seed=0, config=FAST)[0] == "poisson"


def test_a_seed_reproduces_the_reward_exactly() -> None:
    mu, demand = _demand(size=3.0)
    a = planner_reward(mu, _candidate(3.0), demand, seed=5, config=FAST)
    b = planner_reward(mu, _candidate(3.0), demand, seed=5, config=FAST)
    assert a == b and a < 0


def test_recalibrating_a_too_narrow_forecast_pays_in_the_planner() -> None:
    """Algorithm 1 on a Poisson forecast of NB(3) demand: isotonic recalibrators fit on the
    randomized PITs of other days of that demand (and a copula), played through the planner,
    must earn more than the raw Poisson."""
    mu, demand = _demand(size=3.0)
    history = _demand(size=3.0, seed=9)[1]
    rng = np.random.default_rng(2)
    pit = nb.randomized_pit(history, mu[..., 0], nb.POISSON, rng).ravel()
    recal = IsotonicRecalibrator().fit(pit)
    correlation = np.full((H, H), 0.3) + 0.7 * np.eye(H)
    raw = _candidate(nb.POISSON)
    recalibrated = Candidate(raw.size, [recal] * H, correlation)
    rewards = choose(mu, {"raw": raw, "recalibrated": recalibrated}, demand, 0, FAST)[1]["rewards"]
    assert rewards["recalibrated"] > rewards["raw"]


@pytest.mark.parametrize(("n", "limit"), [(5, 40), (40, 40), (88, 40), (500, 40), (7, 3)])
def test_played_series_spread_over_the_scales_within_the_limit(n: int, limit: int) -> None:
    scale = np.random.default_rng(n).lognormal(size=n)
    keep = played_series(scale, limit)
    assert keep.size == min(n, limit) and np.unique(keep).size == keep.size
    assert np.all(np.diff(keep) > 0)
    assert np.argmin(scale) in keep and np.argmax(scale) in keep


def test_independent_days_are_drawn_exactly_as_without_a_copula() -> None:
    """``Candidate.drawn``: the copula keeps the candidate; independent days draw the same
    scenarios, bit for bit, as sampling with no correlation at all (the compare's
    ``calibrated-independent`` arm)."""
    correlation = np.full((H, H), 0.5) + 0.5 * np.eye(H)
    joint = Candidate(np.full((DAYS, SERIES, H), 3.0), [None] * H, correlation)
    assert joint.drawn("copula") is joint
    apart = joint.drawn("independent")
    np.testing.assert_array_equal(apart.correlation, np.eye(H))
    mu = np.array([4.0, 5.0, 6.0, 7.0, 8.0])
    a = nb.sample_paths(mu, 3.0, 200, np.random.default_rng(1), apart.correlation)
    b = nb.sample_paths(mu, 3.0, 200, np.random.default_rng(1), None)
    np.testing.assert_array_equal(a, b)
    c = nb.sample_paths(mu, 3.0, 4000, np.random.default_rng(1), joint.correlation)
    assert np.corrcoef(c[:, 0], c[:, 1])[0, 1] > 0.3  # the copula's days move together
