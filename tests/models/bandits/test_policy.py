"""A policy's configuration (models/bandits/policy.py): its defaults, rules and stored form."""

from __future__ import annotations

from typing import Any

import pytest

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.policy import BOUNDS, MAX_THOMPSON_CELLS, PolicyConfig
from caldec.models.errors import ModelInputError

FEATURES = (
    {"name": "price", "type": "numeric", "vocabulary": None, "buckets": None},
    {"name": "colour", "type": "categorical", "vocabulary": ["red", "blue"], "buckets": None},
)


def test_a_new_policy_gets_its_algorithms_defaults_and_a_stored_one_what_it_had() -> None:
    assert (PolicyConfig(algorithm="callinucb").estimate_noise, PolicyConfig(
        algorithm="callinucb").calibration_fraction) == (True, 0.2)  # fmt: skip
    assert (PolicyConfig().estimate_noise, PolicyConfig().calibration_fraction) == (False, 0.0)
    stored = {"alpha": 2.0, "estimate_noise": False, "calibration_fraction": 0.0}
    old = PolicyConfig.from_stored("callinucb", stored)
    assert (old.alpha, old.estimate_noise, old.calibration_fraction) == (2.0, False, 0.0)
    # a key it lacks (or a null) is the algorithm's default, as for a new policy
    assert old.min_calibration_points == 30 and old.thompson_draws == 1000
    bare = PolicyConfig.from_stored("callinucb", {"estimate_noise": None})
    assert bare == PolicyConfig(algorithm="callinucb")


def test_the_stored_form_round_trips_and_ignores_keys_it_does_not_know() -> None:
    config = PolicyConfig(
        algorithm="callinucb", alpha=0.3, reward_range=(0.0, 5.0), features=FEATURES,
        retired_arms=("b",), archived=True, exploration="thompson", thompson_draws=200,
    )  # fmt: skip
    stored = config.to_stored()
    assert "algorithm" not in stored  # the policy's row holds it
    assert stored["reward_range"] == [0.0, 5.0] and stored["retired_arms"] == ["b"]
    assert stored["archived"] is True and stored["features"] == [dict(f) for f in FEATURES]
    assert PolicyConfig.from_stored("callinucb", {**stored, "from_a_newer_version": 1}) == config
    # the lifecycle's state is written once set (and then shown, as an empty list or false)
    assert not {"archived", "retired_arms"} & set(PolicyConfig().to_stored())
    cleared = PolicyConfig(retired_arms=(), archived=False).to_stored()
    assert (cleared["retired_arms"], cleared["archived"]) == ([], False)


def test_the_configuration_builds_the_model_it_names() -> None:
    assert isinstance(PolicyConfig(algorithm="callinucb").new_model(2, 3), CalLinUCB)
    assert type(PolicyConfig().new_model(2, 3)) is LinUCB
    model = PolicyConfig(algorithm="callinucb", alpha=0.5).model_config(2, 3)
    assert (model.n_arms, model.n_features, model.alpha, model.estimate_noise) == (2, 3, 0.5, True)
    rules = PolicyConfig(exploration="epsilon", epsilon=0.3, seed=4, refit_every_n=9)
    serving = rules.serving_rules()
    assert (serving.exploration.kind, serving.exploration.epsilon) == ("epsilon", 0.3)
    assert (serving.seed, serving.refit_every_n) == (4, 9)
    reward = PolicyConfig(reward_range=(0.0, 2.0), feature_bound=5.0).reward_rules()
    assert reward.reward_error(3.0) is not None and reward.reward_error(1.5) is None
    assert reward.feature_bound == 5.0


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"default_reward": 0.0}, "needs reward_window_seconds"),
        ({"reward_type": "binary", "reward_window_seconds": 60.0, "default_reward": 0.5}, "0 or 1"),
        ({"reward_type": "binary", "reward_window_seconds": 60.0, "multiple_rewards": "sum"},
         "cannot add rewards up"),
        ({"reward_range": (1.0, 1.0)}, "low < high"),
        ({"reward_range": (0.0, 1.0), "reward_window_seconds": 9.0, "default_reward": 2.0},
         "must lie in reward_range"),
        ({"reward_type": "binary", "reward_range": (0.0, 0.5)}, "contain 0 and 1"),
        ({"multiple_rewards": "sum"}, "'sum' needs reward_window_seconds"),
        ({"calibration": "sometimes"}, "calibration must be one of"),
        ({"alpha": -1.0}, "alpha"),
        ({"exploration": "greedy"}, "exploration"),
        ({"feature_bound": float("inf")}, "feature_bound"),
        ({"algorithm": "ucb1"}, "algorithm"),
    ],
)  # fmt: skip
def test_each_rule_is_refused_with_a_model_input_error(given: dict[str, Any], message: str) -> None:
    with pytest.raises(ModelInputError, match=message):
        PolicyConfig(**given)


def test_the_memory_bounds_refuse_one_arm_or_draw_too_many() -> None:
    config = PolicyConfig(exploration="thompson", thompson_draws=1000)
    config.check_shape(MAX_THOMPSON_CELLS // 1000, 10)
    with pytest.raises(ModelInputError, match="thompson_draws"):
        config.check_shape(MAX_THOMPSON_CELLS // 1000 + 1, 10)
    with pytest.raises(ModelInputError, match="n_features"):
        PolicyConfig().check_shape(1000, 64)


def test_a_stored_policy_loads_as_stored_even_where_todays_rules_refuse_it() -> None:
    # an older schema let an unbounded default reward through; a null is a missing key
    stored = {"reward_window_seconds": 60.0, "default_reward": 2e12, "reward_range": None}
    with pytest.raises(ModelInputError, match="must lie in reward_range"):
        PolicyConfig(reward_window_seconds=60.0, default_reward=2e12)
    old = PolicyConfig.from_stored("linucb", stored)
    assert old.default_reward == 2e12 and old.reward_range == PolicyConfig().reward_range
    assert old.reward_rules().default == 2e12


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_every_bound_refuses_the_value_just_past_it(name: str) -> None:
    for op, bound in BOUNDS[name].items():
        past = {"ge": bound - 1e-3 * max(1, abs(bound)), "gt": bound,
                "le": bound + 1e-3 * max(1, abs(bound)), "lt": bound}[op]  # fmt: skip
        if isinstance(bound, int) and not isinstance(bound, bool):
            past = {"ge": bound - 1, "le": bound + 1}.get(op, past)
        with pytest.raises(ModelInputError, match=name):
            PolicyConfig(**{name: past})


def test_a_hybrid_configuration_builds_a_hybrid_model_and_checks_its_arm_features() -> None:
    from caldec.models.bandits.hybrid import HybridLinUCB
    from caldec.models.bandits.hybrid_callinucb import HybridCalLinUCB

    rows = ((1.0, 0.0), (0.0, 1.0))
    calibrated = PolicyConfig(algorithm="callinucb", model="hybrid", arm_features=rows)
    model = calibrated.new_model(2, 3)
    assert isinstance(model, HybridCalLinUCB) and model.config.n_arm_features == 2
    assert model.arm_features_.tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert type(PolicyConfig(model="hybrid", arm_features=rows).new_model(1, 3)) is HybridLinUCB
    bad: list[dict[str, Any]] = [
        {"model": "hybrid"},
        {"model": "hybrid", "arm_features": ((1.0,), (1.0, 2.0))},
        {"model": "hybrid", "arm_features": ((1e308,),)},
        {"model": "hybrid", "arm_features": ((float("nan"),),)},
        {"model": "hybrid", "arm_features": ((0.0,) * 257,)},
        {"model": "disjoint", "arm_features": rows},
        {"model": "bilinear"},
    ]
    for given in bad:
        with pytest.raises(ModelInputError):
            PolicyConfig(**given)
    with pytest.raises(ModelInputError, match="one row per arm"):
        calibrated.check_shape(3, 3)
    with pytest.raises(ModelInputError, match="hybrid model's memory bound"):
        wide = PolicyConfig(model="hybrid", arm_features=((1.0,) * 200,) * 1000)
        wide.check_shape(1000, 10)
