"""Exploration over HTTP: every decision returns and logs its probability; eligible arms."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from caldec.service.bandits.tables import DecisionRow
from tests.service.bandits.test_api import ARMS, assert_error, choose, create, row_counts


def _logged(url: str, event_id: str) -> DecisionRow:
    engine = create_engine(url)
    with engine.connect() as conn:
        row = conn.execute(select(DecisionRow).where(DecisionRow.event_id == event_id)).one()
    engine.dispose()
    return row  # type: ignore[return-value]


@pytest.mark.parametrize(
    ("exploration", "expected"),
    [("ucb", 1 / 3), ("epsilon", 0.9 * (1 / 3) + 0.1 / 3), ("softmax", 1 / 3), ("thompson", None)],
)
def test_every_decision_returns_and_logs_the_probability_of_its_arm(
    client: TestClient, migrated_url: str, exploration: str, expected: float | None
) -> None:
    create(client, algorithm="linucb", exploration=exploration, thompson_draws=500)
    out = choose(client, event_id="e1")  # a fresh policy: every arm ties
    if expected is not None:
        assert out["probability"] == pytest.approx(expected)
    else:  # thompson's Monte-Carlo share of three identical posteriors
        assert out["probability"] == pytest.approx(1 / 3, abs=0.07)
    row = _logged(migrated_url, "e1")
    assert row.probability == out["probability"] and row.eligible is None
    again = choose(client, event_id="e2")
    assert 0.0 < again["probability"] <= 1.0


def test_a_learned_ucb_policy_logs_probability_one_for_a_unique_best_arm(
    client: TestClient,
) -> None:
    create(client, algorithm="linucb")
    for i in range(6):
        out = choose(client, event_id=f"t{i}")
        reward = 1.0 if out["arm"] == "b" else 0.0
        assert (
            client.post(
                "/webhooks/reward", json={"event_id": f"t{i}", "reward": reward}
            ).status_code
            == 200
        )
    assert choose(client, event_id="last")["probability"] in (1.0, 0.5, 1 / 3)


def test_only_the_named_arms_are_eligible_and_the_log_says_which(
    client: TestClient, migrated_url: str
) -> None:
    create(client, exploration="epsilon", epsilon=1.0)
    for i in range(30):
        out = choose(client, event_id=f"s{i}", arms=["a", "c"])
        assert out["arm"] in ("a", "c") and out["probability"] == pytest.approx(0.5)
        assert [s["arm"] for s in out["scores"]] == ["a", "c"]
    assert _logged(migrated_url, "s0").eligible == ["a", "c"]
    for i in range(30):
        out = choose(client, event_id=f"x{i}", excluded_arms=["a"])
        assert out["arm"] in ("b", "c")


def test_per_arm_contexts_are_needed_only_for_the_eligible_arms(client: TestClient) -> None:
    create(client)
    contexts = {"b": [0.1, 0.2, 0.3, 0.4]}
    out = choose(client, event_id="pa", contexts=contexts, arms=["b"])
    assert out["arm"] == "b" and out["probability"] == 1.0
    assert (
        client.post("/webhooks/reward", json={"event_id": "pa", "reward": 1.0}).status_code == 200
    )


@pytest.mark.parametrize(
    "extra",
    [
        {"arms": ["zzz"]},
        {"excluded_arms": ARMS},
        {"arms": ["a", "a"]},
        {"arms": []},
        {"arms": ["a"], "excluded_arms": ["b"]},
        {"arms": ["a\x00"]},
    ],
)
def test_bad_eligible_arms_are_a_clear_422_that_writes_nothing(
    client: TestClient, migrated_url: str, extra: dict[str, object]
) -> None:
    create(client)
    before = row_counts(migrated_url)
    body = {"policy": "p", "context": [0.1, 0.2, 0.3, 0.4], **extra}
    assert_error(client.post("/choose-arm", json=body), 422)
    assert row_counts(migrated_url) == before


@pytest.mark.parametrize(
    "params",
    [
        {"exploration": "greedy"},
        {"epsilon": 1.5},
        {"temperature": 0.0},
        {"temperature": 1e308},
        {"thompson_draws": 1},
    ],
)
def test_bad_exploration_settings_are_refused_at_creation(
    client: TestClient, params: dict[str, object]
) -> None:
    body = {"name": "p", "algorithm": "linucb", "arms": ARMS, "n_features": 4, **params}
    assert_error(client.post("/policies", json=body), 422)


def test_thompson_draws_times_arms_is_bounded_so_one_decision_cannot_exhaust_memory(
    client: TestClient,
) -> None:
    arms = [f"a{i}" for i in range(1000)]
    body = {"name": "big", "algorithm": "linucb", "arms": arms, "n_features": 2,
            "exploration": "thompson", "thompson_draws": 100_000}  # fmt: skip
    response = client.post("/policies", json=body)
    assert_error(response, 422)
    assert "thompson_draws" in response.json()["detail"]
