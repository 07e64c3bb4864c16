"""Replenishment rules: lead time with a pipeline, unit costs, FIFO, case packs, minimum order;
the compiled rollout checked against a brute-force play of the simulator."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import step
from caldec.models.inventory.planner import (
    ItemToPlan,
    PlannerConfig,
    heuristic_order,
    plan_order,
    plan_orders,
)
from caldec.models.inventory.replenishment import PAPER_RULES, Replenishment, advance_pipeline
from caldec.models.inventory.rollout import rollout_values, sequence_outcomes


def _brute_force(q0, pipe, orders, demands, waste_cost, stockout_cost, issuing):
    """The same values, one candidate at a time, by playing ``perishable.step``."""
    out = np.empty(orders.shape[:2])
    for b in range(orders.shape[0]):
        for c in range(orders.shape[1]):
            waste, stock = sequence_outcomes(q0[b], pipe[b], orders[b, c], demands[b], issuing)
            cost = waste_cost[b] * waste.sum(axis=1) + stockout_cost[b] * stock.sum(axis=1)
            out[b, c] = -cost.mean()
    return out


@pytest.mark.parametrize("issuing", ["proportional", "fifo"])
@pytest.mark.parametrize("lead", [1, 2, 4])
@pytest.mark.parametrize("shelf_life", [1, 3])
def test_rollout_values_match_a_brute_force_play_of_the_simulator(issuing, lead, shelf_life):
    rng = np.random.default_rng(lead * 10 + shelf_life)
    items, n, samples, horizon = 3, 40, 25, 5
    q0 = rng.integers(0, 15, (items, shelf_life)).astype(float)
    pipe = rng.integers(0, 15, (items, lead - 1)).astype(float)
    orders = rng.integers(0, 4, (items, n, horizon)).astype(float) * 5  # repeated first orders
    demands = rng.poisson(8, (items, samples, horizon)).astype(float)
    waste_cost, stockout_cost = rng.uniform(0.5, 3, items), rng.uniform(0.5, 3, items)
    got = rollout_values(q0, pipe, orders, demands, waste_cost, stockout_cost, issuing)
    want = _brute_force(q0, pipe, orders, demands, waste_cost, stockout_cost, issuing)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_rollout_values_hold_with_many_first_orders_and_items_that_have_few():
    """More distinct first orders than one block of shared states (256), beside an item with
    four: the padding and the blocks must not mix candidates up."""
    rng = np.random.default_rng(9)
    n, samples = 700, 12
    orders = rng.integers(0, 4, (2, n, 5)).astype(float)
    orders[0, :, 0] = rng.permutation(np.arange(n) % 600)  # 600 levels, shuffled
    q0, pipe = rng.integers(0, 9, (2, 3)).astype(float), np.zeros((2, 0))
    demands = rng.poisson(5, (2, samples, 5)).astype(float)
    costs = np.ones(2)
    got = rollout_values(q0, pipe, orders, demands, costs, costs, "proportional")
    want = _brute_force(q0, pipe, orders, demands, costs, costs, "proportional")
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_fifo_sells_the_oldest_units_first():
    day = step([[4, 5, 6]], [0], [7], issuing="fifo")
    # 4 units expiring tomorrow and 3 of the next age sold; nothing left to waste
    assert day.waste.tolist() == [0.0]
    assert day.inventory.tolist() == [[2.0, 6.0, 0.0]]
    random = step([[4, 5, 6]], [0], [7], np.random.default_rng(0), issuing="random")
    assert random.sales.tolist() == day.sales.tolist() == [7.0]


def test_feasible_orders_are_whole_case_packs_and_zero_or_at_least_the_minimum():
    rules = Replenishment(case_pack=6, min_order=20)
    assert rules.feasible([0, 1, 6, 7, 24, 25]).tolist() == [0, 24, 24, 24, 24, 30]
    assert rules.order_levels(40).tolist() == [0, 24, 30, 36, 42]
    assert PAPER_RULES.order_levels(3).tolist() == [0, 1, 2, 3]


def test_a_huge_order_range_is_never_built_as_an_array():
    rules = Replenishment(case_pack=7)
    assert rules.n_levels(3e9) == 2 + (math.ceil(3e9 / 7) * 7 - 7) // 7
    assert rules.level([0, 1, 2, rules.n_levels(3e9) - 1]).tolist()[:3] == [0, 7, 14]
    plan = plan_order([0, 0, 0], [9e8] * 5, [1e7] * 5, np.random.default_rng(0),
                      PlannerConfig(n_candidates=200, n_samples=20))  # fmt: skip
    assert 0 <= plan.order <= 1e9


def test_a_slow_item_with_a_long_tail_is_searched_past_its_gaussian_mean():
    """loc -2, scale 10: the censored mean is about 3 and the 95% quantile about 14; the old
    range (3 x max loc) offered only orders 0 and 1."""
    config = PlannerConfig(n_candidates=2000, n_samples=300)
    plan = plan_order([0, 0, 0], [-2.0] * 5, [10.0] * 5, np.random.default_rng(0), config,
                      rules=replace(PAPER_RULES, stockout_cost=10.0))  # fmt: skip
    assert plan.order > 1


def test_bad_rules_are_refused():
    for bad in ({"lead_time": 0}, {"shelf_life": 0}, {"case_pack": 0}, {"waste_cost": -1.0},
                {"stockout_cost": float("inf")}, {"issuing": "lifo"},
                {"waste_cost": 0.0, "stockout_cost": 0.0}):  # fmt: skip
        with pytest.raises(ModelInputError):
            Replenishment(**bad)


def test_the_pipeline_delivers_orders_after_the_lead_time():
    arriving, left = advance_pipeline([3.0, 4.0], 5.0)
    assert arriving == 3.0 and left.tolist() == [4.0, 5.0]
    # an order placed today arrives on day `lead`: with lead 3 and an empty shelf, days 0-2 are
    # stock-outs whatever the order, day 3 is served by it
    waste, stock = sequence_outcomes([0, 0], [0, 0], [10, 0, 0, 0], np.full((1, 4), 10.0))
    assert stock.tolist() == [[10.0, 10.0, 10.0, 0.0]] and waste.sum() == 0


def test_the_heuristic_orders_for_the_day_its_order_arrives():
    assert heuristic_order([0, 0, 0], [10.0, 10.0]) == 15  # the paper's: tomorrow
    lead2 = Replenishment(lead_time=2)
    # 12 in the pipeline arrive tomorrow; 2 of them are left on day 2 after its demand of 10
    assert heuristic_order([0, 0, 0], [10.0, 10.0, 20.0], rules=lead2, pipeline=[12]) == 28
    packed = replace(lead2, case_pack=12)
    assert heuristic_order([0, 0, 0], [10.0, 10.0, 20.0], rules=packed, pipeline=[12]) == 36


def test_the_planner_with_the_true_demand_orders_what_arrives_when_it_is_needed():
    """Known answer: demand is exactly 10 a day, units keep one day, lead time 2 with 10 on the
    way, a 3-day horizon. Today's order is on the shelf on day 2 only: any order but 10 makes
    day 2 short (stock-outs) or leaves units that spoil."""
    rules = Replenishment(lead_time=2, issuing="fifo", shelf_life=1)
    config = PlannerConfig(n_candidates=5000, n_samples=20, horizon=3, max_order_factor=2.0)
    plan = plan_order([0], [10.0] * 3, [1e-6] * 3, np.random.default_rng(0), config,
                      rules=rules, pipeline=[10.0])  # fmt: skip
    assert plan.order == 10
    assert plan.expected_reward == pytest.approx(-10.0, abs=1e-3)  # day 0's stock-out only


def test_a_dearer_stockout_makes_the_planner_order_more():
    config = PlannerConfig()
    cheap = dear = 0
    for seed in range(4):
        args = ([0, 0, 5], [10.0] * 5, [4.0] * 5)
        cheap += plan_order(*args, np.random.default_rng(seed), config).order
        dear += plan_order(*args, np.random.default_rng(seed), config,
                           rules=replace(PAPER_RULES, stockout_cost=20.0)).order  # fmt: skip
    assert dear >= cheap + 4 * 2  # two units more a day on average


def test_plans_respect_case_packs_and_the_minimum_order():
    rules = Replenishment(case_pack=5, min_order=12)
    for optimizer in ("random_shooting", "cem"):
        config = PlannerConfig(n_candidates=500, n_samples=50, optimizer=optimizer)
        plan = plan_order([0, 0, 0], [9.0] * 5, [2.0] * 5, np.random.default_rng(1), config,
                          rules=rules)  # fmt: skip
        assert all(q == 0 or (q % 5 == 0 and q >= 15) for q in plan.sequence.tolist())
        assert plan.order > 0


def test_a_batch_plans_each_item_as_it_would_be_planned_alone():
    config = PlannerConfig(n_candidates=800, n_samples=60)
    lead2 = Replenishment(lead_time=2, waste_cost=2.0)
    items = [
        ItemToPlan(np.zeros(3), np.full(5, 10.0), np.full(5, 3.0), np.random.default_rng(1)),
        ItemToPlan(np.array([1.0, 2.0, 3.0]), np.full(5, 40.0), np.full(5, 9.0),
                   np.random.default_rng(2), rules=lead2, pipeline=np.array([30.0])),
        ItemToPlan(np.zeros(3), np.full(5, 4.0), np.full(5, 1.0), np.random.default_rng(3)),
    ]  # fmt: skip
    batch = plan_orders(items, config)
    rng = np.random.default_rng
    rng = np.random.default_rng
    alone = [
        plan_order(np.zeros(3), np.full(5, 10.0), np.full(5, 3.0), rng(1), config),
        plan_order([1.0, 2.0, 3.0], np.full(5, 40.0), np.full(5, 9.0), np.random.default_rng(2),
                   config, rules=lead2, pipeline=[30.0]),
        plan_order(np.zeros(3), np.full(5, 4.0), np.full(5, 1.0), rng(3), config),
    ]  # fmt: skip
    assert [p.order for p in batch] == [p.order for p in alone]
    assert [p.expected_reward for p in batch] == pytest.approx([p.expected_reward for p in alone])


def test_a_lead_time_that_leaves_no_day_on_the_shelf_is_refused():
    with pytest.raises(ModelInputError, match="lead time"):
        plan_order([0, 0, 0], [1.0] * 5, [1.0] * 5, np.random.default_rng(0),
                   rules=Replenishment(lead_time=5), pipeline=[0, 0, 0, 0])  # fmt: skip
