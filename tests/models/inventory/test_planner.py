from __future__ import annotations

import numpy as np
import pytest

from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import simulate
from caldec.models.inventory.planner import (
    PlannerConfig,
    demand_samples,
    heuristic_order,
    plan_order,
    rollout_value,
)


def test_rollout_value_is_the_mean_reward_of_the_simulator_with_expected_issuing() -> None:
    rng = np.random.default_rng(0)
    inventory = np.array([2.0, 0.0, 5.0])
    orders = rng.integers(0, 10, size=(7, 4)).astype(float)
    demands = rng.poisson(5, size=(11, 4)).astype(float)
    values = rollout_value(inventory, orders, demands)
    for i in range(7):
        _, _, waste, stockouts = simulate(
            np.tile(inventory, (11, 1)),
            np.tile(orders[i], (11, 1)),
            demands,
            issuing="proportional",
        )
        assert values[i] == pytest.approx(-(waste + stockouts).sum(axis=1).mean(), rel=1e-5)


def test_mpc_orders_what_steady_demand_needs_and_nothing_when_stock_would_spoil() -> None:
    config = PlannerConfig(n_candidates=3000, n_samples=100)
    steady = plan_order([0, 0, 0], [10.0] * 5, [0.5] * 5, np.random.default_rng(1), config)
    assert 9 <= steady.order <= 12
    glut = plan_order([0, 0, 40], [1.0] * 5, [0.1] * 5, np.random.default_rng(2), config)
    assert glut.order <= 1


def test_cem_plans_as_well_as_random_shooting_with_fewer_evaluations() -> None:
    args = ([0, 0, 0], [10.0] * 5, [0.5] * 5)
    shooting = PlannerConfig(n_candidates=5000, n_samples=100)
    cem = PlannerConfig(optimizer="cem", n_samples=100, cem_population=200, cem_iterations=5)
    assert cem.cem_population * cem.cem_iterations < shooting.n_candidates / 4
    rs_plan = plan_order(*args, np.random.default_rng(1), shooting)
    cem_plan = plan_order(*args, np.random.default_rng(1), cem)
    # both sequences judged on the same fresh scenarios, none of which either planner saw
    demands = demand_samples(args[1], args[2], 20_000, np.random.default_rng(99))
    rs_value, cem_value = rollout_value(args[0], [rs_plan.sequence, cem_plan.sequence], demands)
    assert cem_value >= rs_value - 0.02 * abs(rs_value) - 0.05
    assert 9 <= cem_plan.order <= 12


def test_a_seed_reproduces_the_plan() -> None:
    args = ([1, 2, 3, 4, 5], [8.0, 9, 10, 9, 8], [2.0] * 5)
    a = plan_order(*args, np.random.default_rng(5), PlannerConfig(n_candidates=500, n_samples=50))
    b = plan_order(*args, np.random.default_rng(5), PlannerConfig(n_candidates=500, n_samples=50))
    assert a.order == b.order and a.expected_reward == b.expected_reward
    np.testing.assert_array_equal(a.sequence, b.sequence)


def test_recalibrated_demand_samples_follow_the_recalibrator() -> None:
    rng = np.random.default_rng(3)
    # A forecaster twice too confident: PIT values of the truth spread like N(0, 2) in z.
    from scipy.stats import norm

    recal = IsotonicRecalibrator().fit(norm.cdf(2.0 * rng.normal(size=4000)))
    raw = demand_samples([100.0], [5.0], 20_000, np.random.default_rng(4))
    wide = demand_samples([100.0], [5.0], 20_000, np.random.default_rng(4), [recal])
    assert np.std(wide) == pytest.approx(2.0 * np.std(raw), rel=0.1)
    assert np.all(demand_samples([0.5], [3.0], 100, rng) >= 0)


def test_heuristic_tops_up_to_one_and_a_half_times_expected_demand() -> None:
    assert heuristic_order([0, 0, 0], [10.0, 10.0]) == 15
    assert heuristic_order([0, 0, 30], [10.0, 10.0]) == 0  # 20 left after today covers 15
    with pytest.raises(ModelInputError):
        plan_order([0, 0], [1.0] * 3, [1.0] * 3, np.random.default_rng(0))


def test_the_forecast_demand_is_the_gaussian_censored_at_zero() -> None:
    from caldec.models.inventory.planner import demand_moments, demand_samples

    loc = np.array([-3.0, -1.0, 0.0, 2.0, 40.0])
    scale = np.array([2.0, 1.0, 1.5, 3.0, 5.0])
    mean, std = demand_moments(loc, scale)
    assert np.all(mean >= 0.0) and np.all(std >= 0.0)
    rng = np.random.default_rng(0)
    draws = np.maximum(loc + scale * rng.normal(size=(400_000, loc.size)), 0.0)
    tolerance = 4 * scale / np.sqrt(draws.shape[0])  # four Monte Carlo standard errors
    assert np.all(np.abs(mean - draws.mean(axis=0)) < tolerance)
    assert np.all(np.abs(std - draws.std(axis=0)) < tolerance)
    assert abs(mean[-1] - 40.0) < 1e-6  # far above zero: the Gaussian's own mean
    # the planner samples this very distribution (up to rounding to units)
    samples = demand_samples(loc, scale, 200_000, np.random.default_rng(1))
    assert np.all(np.abs(samples.mean(axis=0) - mean) < 0.3 + 4 * scale / np.sqrt(200_000))


def test_the_heuristic_orders_from_a_negative_gaussian_forecast() -> None:
    from caldec.models.inventory.planner import demand_moments

    mean, _ = demand_moments(np.array([-0.8, -0.5]), np.array([0.6, 0.7]))
    order = heuristic_order(np.zeros(3), mean[:2])
    assert order == round(1.5 * mean[1]) and order >= 0
