"""The HTTP schema of a policy takes its defaults and rules from ``PolicyConfig``."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from caldec.models.bandits.policy import BOUNDS, PolicyConfig
from caldec.service.bandits.schemas import PolicyCreate, PolicyParams

ARMS = [f"a{i}" for i in range(1000)]


def test_the_http_schema_takes_every_default_from_the_configuration() -> None:
    config = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}
    schema = PolicyParams.model_fields
    assert set(schema) <= set(config)  # every HTTP parameter is a configuration field
    for name, field in schema.items():
        expected = None if name in ("estimate_noise", "calibration_fraction") else config[name]
        assert field.default == expected, name  # None: the algorithm's, filled in by the config


def test_the_stored_form_of_post_policies_holds_every_parameter_resolved() -> None:
    body = {"name": "p", "algorithm": "callinucb", "arms": ["a", "b"], "n_features": 3}
    request = PolicyCreate(**body)
    stored = request.config(request.algorithm).to_stored()
    # model (and a hybrid policy's arm_features) describe the policy's arms: PolicyCreate's
    assert set(stored) == set(PolicyParams.model_fields) | {"model"}
    assert stored["estimate_noise"] is True and stored["calibration_fraction"] == 0.2
    assert PolicyConfig.from_stored("callinucb", stored) == request.config("callinucb")
    hybrid = PolicyCreate(**body, model="hybrid", arm_features={"b": [2.0, 0.5], "a": [1.0, -1.0]})
    stored = hybrid.config(hybrid.algorithm).to_stored()
    assert stored["model"] == "hybrid"
    assert stored["arm_features"] == [[1.0, -1.0], [2.0, 0.5]]  # in the policy's arm order
    assert PolicyConfig.from_stored("callinucb", stored) == hybrid.config("callinucb")


@pytest.mark.parametrize(
    "given",
    [
        {"default_reward": 0.0},
        {"reward_type": "binary", "reward_window_seconds": 60.0, "multiple_rewards": "sum"},
        {"reward_range": (1.0, 1.0)},
        {"multiple_rewards": "sum"},
        {"exploration": "thompson", "thompson_draws": 100_000, "arms": ARMS[:51]},
        {"arms": ARMS, "n_features": 64},
    ],
)  # fmt: skip
def test_the_schema_refuses_what_the_configuration_refuses(given: dict[str, Any]) -> None:
    body = {"name": "p", "algorithm": "linucb", "arms": ["a"], "n_features": 2, **given}
    with pytest.raises(ValueError):  # pydantic's ValidationError: a 422
        PolicyCreate(**body)
    config = {k: v for k, v in body.items() if k not in ("name", "arms", "n_features")}
    with pytest.raises(ValueError):
        PolicyConfig(**config).check_shape(len(body["arms"]), int(body["n_features"]))


def test_the_schema_bounds_are_the_configurations() -> None:
    fields = PolicyParams.model_fields
    for name, bounds in BOUNDS.items():
        found = {
            op: getattr(m, op) for m in fields[name].metadata for op in bounds if hasattr(m, op)
        }
        assert found == bounds, name
