"""What-if: what an order is expected to do, for ``POST /orders/evaluate``.

[ours] Ordering ``quantity`` today is scored as MPC scores a candidate: over the demand samples
of the item's forecast, with the later days of the horizon ordered by the best continuation the
planner finds (its candidates with their first order set to ``quantity``). The samples and the
candidates come from the item's own generator in the planner's order (same event id), so the
what-if of the planner's own order scores it on the plan's samples with the plan's sequence
among its continuations: at least the plan's expected reward, more when another candidate's
continuation suits that order better. With ``optimizer="policy"`` the later days follow the
order-up-to rule the policy search picks on the same samples (``planner.rule_factors``),
played closed-loop on each sample (the plan's own reward for its own order); the sequence shown
is the rule's orders on the mean path. With ``optimizer="combined"`` the continuation comes from
the family the planner chose for the item on these samples (``_rules_win``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.inventory.planner import (
    ItemToPlan,
    PlannerConfig,
    check_item,
    demand_samples,
    draw_candidates,
    plan_policies,
    rule_factors,
)
from caldec.models.inventory.policy_search import policy_outcomes, policy_path
from caldec.models.inventory.rollout import rollout_values, sequence_outcomes
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class Evaluation:
    """``waste`` and ``stockouts`` are expected per day ahead; ``cost`` is the horizon's cost
    under each demand sample (``S``)."""

    quantity: float
    sequence: FloatArray
    waste: FloatArray
    stockouts: FloatArray
    cost: FloatArray


def evaluate_order(
    item: ItemToPlan, quantity: float, config: PlannerConfig | None = None
) -> Evaluation:
    """``quantity`` as given (the caller makes it feasible: ``Replenishment.feasible``)."""
    config = config or PlannerConfig()
    check_item(item, config)
    if not np.isfinite(quantity) or quantity < 0:
        raise ModelInputError("the quantity must be finite and non-negative")
    demands = (
        item.samples
        if item.samples is not None
        else demand_samples(item.loc, item.scale, config.n_samples, item.rng, item.recalibrators)
    )
    if config.optimizer == "policy":
        return _with_rule(item, demands, quantity)
    candidates = draw_candidates(item, demands, config)
    if config.optimizer == "combined" and _rules_win(item, demands, candidates, config):
        return _with_rule(item, demands, quantity)
    return _with_sequence(item, demands, quantity, candidates)


def _rules_win(
    item: ItemToPlan, demands: FloatArray, candidates: FloatArray, config: PlannerConfig
) -> bool:
    """Whether the combined planner planned this item with the rules: its best rule scores
    above the best of its own (unchanged) sequences, as ``plan_orders`` decides."""
    rules = item.rules
    values = rollout_values(
        item.inventory[None], item.pipeline[None], candidates[None], demands[None],
        rules.waste_cost, rules.stockout_cost, rules.rollout_issuing,
    )[0]  # fmt: skip
    return plan_policies([item], [demands], config)[0].expected_reward > float(values.max())


def _with_rule(item: ItemToPlan, demands: FloatArray, quantity: float) -> Evaluation:
    """``quantity`` today, then the order-up-to rule the policy search picks."""
    rules = item.rules
    factor = float(rule_factors([item], demands[None])[0])
    waste, stockouts, _ = policy_outcomes(
        item.inventory, item.pipeline, demands, factor, quantity, rules.feasible,
        rules.rollout_issuing,
    )  # fmt: skip
    sequence = policy_path(
        item.inventory, item.pipeline, demands.mean(axis=0), factor, quantity,
        rules.feasible, rules.rollout_issuing,
    )  # fmt: skip
    cost = rules.cost(waste, stockouts).sum(axis=1)
    return Evaluation(float(quantity), sequence, waste.mean(axis=0), stockouts.mean(axis=0), cost)


def _with_sequence(
    item: ItemToPlan, demands: FloatArray, quantity: float, candidates: FloatArray
) -> Evaluation:
    """``quantity`` today, then the best of the planner's random sequences after it."""
    rules = item.rules
    candidates = candidates.copy()
    candidates[:, 0] = quantity
    values = rollout_values(
        item.inventory[None], item.pipeline[None], candidates[None], demands[None],
        rules.waste_cost, rules.stockout_cost, rules.rollout_issuing,
    )[0]  # fmt: skip
    sequence = candidates[int(np.argmax(values))]
    waste, stockouts = sequence_outcomes(
        item.inventory, item.pipeline, sequence, demands, rules.rollout_issuing
    )
    cost = rules.cost(waste, stockouts).sum(axis=1)
    return Evaluation(float(quantity), sequence, waste.mean(axis=0), stockouts.mean(axis=0), cost)
