from __future__ import annotations

from dataclasses import replace
from typing import get_args, get_type_hints

import numpy as np
import pytest
from scipy.stats import poisson

from caldec.models.errors import ModelInputError
from caldec.models.inventory.planner import (
    OPTIMIZERS,
    ItemToPlan,
    PlannerConfig,
    heuristic_order,
    plan_orders,
)
from caldec.models.inventory.policy_search import policy_path, policy_values
from caldec.models.inventory.replenishment import Replenishment
from caldec.models.inventory.rollout import rollout_values
from caldec.models.inventory.whatif import evaluate_order

POLICY = PlannerConfig(optimizer="policy", n_samples=2000)


def _values(rules: Replenishment, on_hand, pipeline, means, demands, factors, first):  # type: ignore[no-untyped-def]
    ones = np.ones(1)
    return policy_values(
        np.asarray([on_hand], float), np.asarray([pipeline], float).reshape(1, -1),
        np.asarray([means], float), np.asarray([demands], float),
        np.asarray([factors], float), np.asarray([first], float),
        ones * rules.waste_cost, ones * rules.stockout_cost, ones * rules.case_pack,
        ones * rules.smallest_order, rules.rollout_issuing,
    )[0]  # fmt: skip


@pytest.mark.parametrize(("lead_time", "issuing"), [(1, "random"), (2, "random"), (3, "fifo")])
def test_on_certain_demand_the_rule_costs_what_its_order_sequence_costs(
    lead_time: int, issuing: str
) -> None:
    rules = Replenishment(lead_time=lead_time, case_pack=4, min_order=6, issuing=issuing)  # type: ignore[arg-type]
    on_hand, pipeline = [3.0, 0.0, 7.0], [5.0] * rules.pipeline_length
    means = np.array([9.0, 12.0, 6.0, 10.0, 8.0])
    for factor, first in [(1.5, -1.0), (0.7, 20.0), (2.5, 0.0)]:
        value = _values(rules, on_hand, pipeline, means, means[None], [factor], [first])[0]
        rule = float(heuristic_order(on_hand, means, factor, rules, pipeline))
        a0 = first if first >= 0 else rule
        orders = policy_path(
            np.asarray(on_hand), np.asarray(pipeline), means, factor, a0, rules.feasible,
            rules.rollout_issuing,
        )  # fmt: skip
        assert np.all(orders == rules.feasible(orders))
        expected = rollout_values(
            np.asarray([on_hand]), np.asarray([pipeline]).reshape(1, -1), orders[None, None],
            means[None, None], issuing=rules.rollout_issuing,
        )[0, 0]  # fmt: skip
        assert value == pytest.approx(expected, abs=1e-4)


def test_with_a_one_day_shelf_life_the_first_order_is_the_newsvendor_quantile() -> None:
    # every unit lives one day: each order is a newsvendor, whose best order is the demand's
    # stockout / (stockout + waste) quantile, whatever the rule does afterwards
    rules = Replenishment(shelf_life=1, waste_cost=1.0, stockout_cost=3.0)
    rng = np.random.default_rng(0)
    for mean in (4.0, 20.0, 80.0):
        demands = rng.poisson(mean, size=(4000, 5)).astype(float)
        item = ItemToPlan(np.zeros(1), np.full(5, mean), np.sqrt(np.full(5, mean)), rng,
                          rules=rules, samples=demands)  # fmt: skip
        plan = plan_orders([item], POLICY)[0]
        assert abs(plan.order - poisson.ppf(0.75, mean)) <= 1


def test_the_search_never_scores_below_the_paper_heuristic_on_its_own_scenarios() -> None:
    rules = Replenishment()
    rng = np.random.default_rng(3)
    demands = rng.negative_binomial(3, 3 / (3 + 15.0), size=(500, 5)).astype(float)
    item = ItemToPlan(np.array([2.0, 0.0, 4.0]), np.full(5, 15.0), np.full(5, 9.0), rng,
                      rules=rules, samples=demands)  # fmt: skip
    plan = plan_orders([item], PlannerConfig(optimizer="policy", n_samples=500))[0]
    heuristic = _values(rules, item.inventory, [], demands.mean(0), demands, [1.5], [-1.0])[0]
    assert plan.expected_reward >= heuristic
    assert plan.sequence.shape == (5,) and plan.sequence[0] == plan.order


def test_a_seed_reproduces_the_policy_plan_and_items_do_not_depend_on_each_other() -> None:
    def item(seed: int, mean: float) -> ItemToPlan:
        return ItemToPlan(np.zeros(3), np.full(5, mean), np.full(5, mean**0.5),
                          np.random.default_rng(seed))  # fmt: skip

    config = PlannerConfig(optimizer="policy", n_samples=200)
    alone = plan_orders([item(1, 30.0)], config)[0]
    together = plan_orders([item(1, 30.0), item(2, 5.0)], config)[0]
    assert alone.order == together.order and alone.expected_reward == together.expected_reward


def test_the_plan_is_never_worse_than_the_best_rule_when_the_first_orders_are_thinned() -> None:
    # more feasible first orders than MAX_FIRST_ORDERS: the rule's own first order (1,000 here,
    # off the thinned grid) is still a candidate
    rules = Replenishment(shelf_life=1)
    demands = np.tile([1000.0, 1000.0, 1500.0, 1000.0, 1000.0], (50, 1))
    item = ItemToPlan(np.array([1000.0]), demands[0], np.zeros(5), np.random.default_rng(0),
                      rules=rules, samples=demands)  # fmt: skip
    plan = plan_orders([item], PlannerConfig(optimizer="policy", n_samples=50))[0]
    assert plan.order == 1000 and plan.expected_reward == pytest.approx(0.0, abs=1e-3)


def test_the_what_if_of_the_policy_plan_replays_it() -> None:
    config = PlannerConfig(optimizer="policy", n_samples=300)

    def item() -> ItemToPlan:
        return ItemToPlan(np.array([3.0, 0.0, 6.0]), np.full(5, 14.0), np.full(5, 6.0),
                          np.random.default_rng(9), rules=Replenishment(case_pack=2))  # fmt: skip

    plan = plan_orders([item()], config)[0]
    what_if = evaluate_order(item(), float(plan.order), config)
    np.testing.assert_array_equal(what_if.sequence, plan.sequence)
    assert -what_if.cost.mean() == pytest.approx(plan.expected_reward, rel=1e-4)


def _combined_items() -> list[ItemToPlan]:
    # a fast item (rules do well) and a slow one in case packs (sequences can batch orders)
    return [
        ItemToPlan(np.array([3.0, 0.0, 6.0]), np.full(5, 14.0), np.full(5, 6.0),
                   np.random.default_rng(9), rules=Replenishment(case_pack=2)),
        ItemToPlan(np.array([0.0, 1.0, 0.0]), np.full(5, 1.2), np.full(5, 1.1),
                   np.random.default_rng(4), rules=Replenishment(case_pack=6)),
    ]  # fmt: skip


def test_the_combined_plan_is_the_better_of_random_shooting_and_the_policy_search() -> None:
    plans = {
        name: plan_orders(_combined_items(), PlannerConfig(optimizer=name, n_samples=300))
        for name in ("random_shooting", "policy", "combined")
    }
    for k in range(2):
        best = max((plans["random_shooting"][k], plans["policy"][k]),
                   key=lambda p: p.expected_reward)  # fmt: skip
        combined = plans["combined"][k]
        assert (combined.order, combined.expected_reward) == (best.order, best.expected_reward)
        np.testing.assert_array_equal(combined.sequence, best.sequence)
    # the two items are planned by different searches, so both halves are exercised
    assert plans["policy"][0].expected_reward > plans["random_shooting"][0].expected_reward
    assert plans["random_shooting"][1].expected_reward > plans["policy"][1].expected_reward


@pytest.mark.parametrize("seed", range(6))
def test_the_what_if_of_a_combined_plan_keeps_its_family_and_scores_at_least_the_plan(
    seed: int,
) -> None:
    config = PlannerConfig(optimizer="combined", n_samples=200)

    def items() -> list[ItemToPlan]:
        rng = np.random.default_rng(seed)
        means = rng.uniform(1.0, 30.0, size=4)
        return [
            ItemToPlan(rng.integers(0, 12, size=3).astype(float), np.full(5, m),
                       np.full(5, 0.6 * m), np.random.default_rng([seed, k]),
                       rules=Replenishment(case_pack=int(rng.integers(1, 4))))
            for k, m in enumerate(means)
        ]  # fmt: skip

    combined = plan_orders(items(), config)
    rules = plan_orders(items(), replace(config, optimizer="policy"))
    shooting = plan_orders(items(), replace(config, optimizer="random_shooting"))
    for k, plan in enumerate(combined):
        what_if = evaluate_order(items()[k], float(plan.order), config)
        if rules[k].expected_reward > shooting[k].expected_reward:  # by the rules: replayed
            np.testing.assert_array_equal(what_if.sequence, plan.sequence)
            assert -what_if.cost.mean() == pytest.approx(plan.expected_reward, rel=1e-4)
        else:  # by a sequence: the plan's own is among the what-if's continuations
            assert -what_if.cost.mean() >= plan.expected_reward - 1e-3 * abs(plan.expected_reward)


def test_an_unknown_optimizer_is_refused_and_the_type_lists_every_known_one() -> None:
    with pytest.raises(ModelInputError, match="optimizer must be one of"):
        PlannerConfig(optimizer="auto")  # type: ignore[arg-type]
    assert get_args(get_type_hints(PlannerConfig)["optimizer"]) == OPTIMIZERS
