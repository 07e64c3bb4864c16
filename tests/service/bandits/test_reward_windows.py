"""Reward windows, default rewards, late rewards and several rewards per event, over HTTP
against real SQLite files and PostgreSQL databases."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from caldec.service.bandits.runtime import load_runtime
from caldec.service.bandits.settling import settle_due
from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardMessageRow, RewardRow
from tests.service.bandits.test_api import assert_error, choose, create

WINDOW = 0.6


def reward(client: TestClient, event_id: str, value: float, **extra: Any) -> Any:
    return client.post("/webhooks/reward", json={"event_id": event_id, "reward": value, **extra})


def status_of(response: Any) -> str:
    assert response.status_code == 200, response.text
    return str(response.json()["results"][0]["status"])


def settle(client: TestClient, name: str = "p") -> int:
    state = client.app.state  # type: ignore[attr-defined]
    runtime = state.registry.get(name)
    return settle_due(state.session_factory, runtime, state.coordination, apply=True)


def rows(url: str, table: Any) -> list[Any]:
    engine = create_engine(url)
    with engine.connect() as conn:
        out = list(conn.execute(select(table).order_by(table.c.id)).mappings())
    engine.dispose()
    return out


def assert_model_is_log_replay(client: TestClient, name: str = "p") -> None:
    """The serving model equals the stored version plus every row of ``rewards``, replayed."""
    state = client.app.state  # type: ignore[attr-defined]
    serving = state.registry.get(name)
    with state.session_factory() as session:
        policy = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).one()
        fresh = load_runtime(session, policy)
    for key, value in serving.model.regression_state().items():
        np.testing.assert_allclose(value, fresh.model.regression_state()[key], rtol=1e-12)
    assert serving.log_position == fresh.log_position
    assert serving.n_calibration == fresh.n_calibration


def test_default_reward_for_silent_events_and_late_rewards_are_logged_not_learned(
    client: TestClient, migrated_url: str
) -> None:
    create(client, algorithm="linucb", reward_window_seconds=WINDOW, default_reward=-1.0)
    events = [choose(client)["event_id"] for _ in range(3)]
    assert status_of(reward(client, events[0], 1.0)) == "recorded"
    assert settle(client) == 0  # windows still open
    time.sleep(WINDOW + 0.2)
    assert settle(client) == 3
    learned = {
        r["decision_id"]: (r["reward"], r["source"])
        for r in rows(migrated_url, RewardRow.__table__)
    }
    assert sorted(learned.values()) == [(-1.0, "default"), (-1.0, "default"), (1.0, "webhook")]
    assert_model_is_log_replay(client)

    before = client.app.state.registry.get("p").model.regression_state()  # type: ignore[attr-defined]
    late = reward(client, events[1], 5.0, reward_id="r1")
    assert status_of(late) == "late" and late.json()["late"] == 1
    assert late.json()["results"][0]["used_for"] is None  # logged, not learned
    assert status_of(reward(client, events[1], 5.0, reward_id="r1")) == "duplicate"
    assert_error(reward(client, events[1], 6.0, reward_id="r1"), 409)
    after = client.app.state.registry.get("p").model.regression_state()  # type: ignore[attr-defined]
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    messages = rows(migrated_url, RewardMessageRow.__table__)
    assert [(m["kind"], m["reward"], m["reward_key"]) for m in messages] == [("late", 5.0, "r1")]
    assert len(rows(migrated_url, RewardRow.__table__)) == 3
    assert settle(client) == 0  # settled events are not settled again


def test_without_a_default_silent_events_learn_nothing(
    client: TestClient, migrated_url: str
) -> None:
    create(client, algorithm="linucb", reward_window_seconds=WINDOW)
    first, second = choose(client)["event_id"], choose(client)["event_id"]
    time.sleep(WINDOW + 0.2)
    assert status_of(reward(client, first, 1.0)) == "late"  # window closed, not yet settled
    assert settle(client) == 2
    assert rows(migrated_url, RewardRow.__table__) == []
    assert status_of(reward(client, second, 2.0)) == "late"
    decisions = rows(migrated_url, DecisionRow.__table__)
    assert all(d["settled"] for d in decisions)
    assert client.get("/policies/p").json()["counts"]["rewards"] == 0


def test_sum_adds_up_the_rewards_within_the_window(client: TestClient, migrated_url: str) -> None:
    create(client, algorithm="linucb", reward_window_seconds=WINDOW, multiple_rewards="sum")
    event = choose(client)["event_id"]
    assert status_of(reward(client, event, 1.5, reward_id="click")) == "pending"
    assert status_of(reward(client, event, 2.0, reward_id="buy")) == "pending"
    assert status_of(reward(client, event, 2.0, reward_id="buy")) == "duplicate"
    assert_error(reward(client, event, 3.0, reward_id="buy"), 409)
    assert rows(migrated_url, RewardRow.__table__) == []  # nothing learned before the close
    time.sleep(WINDOW + 0.2)
    assert status_of(reward(client, event, 9.0, reward_id="refund")) == "late"
    assert settle(client) == 1
    learned = rows(migrated_url, RewardRow.__table__)
    assert [(r["reward"], r["source"]) for r in learned] == [(3.5, "sum")]
    assert_model_is_log_replay(client)


def test_earliest_reward_counts_within_the_window(client: TestClient, migrated_url: str) -> None:
    create(client, algorithm="linucb", reward_window_seconds=30.0, default_reward=0.0)
    event = choose(client)["event_id"]
    assert status_of(reward(client, event, 1.0)) == "recorded"
    assert status_of(reward(client, event, 1.0)) == "duplicate"
    assert_error(reward(client, event, 2.0), 409)
    batch = client.post(
        "/webhooks/reward",
        json={"events": [{"event_id": event, "reward": 1.0}, {"event_id": "nope", "reward": 1.0}]},
    )
    assert_error(batch, 404)
    assert [r["reward"] for r in rows(migrated_url, RewardRow.__table__)] == [1.0]


def test_default_rewards_train_but_never_calibrate(client: TestClient) -> None:
    create(
        client, reward_window_seconds=WINDOW, default_reward=0.0, calibration="prequential",
        refit_every_n=10**6,
    )  # fmt: skip
    events = [choose(client)["event_id"] for _ in range(4)]
    reward(client, events[0], 1.0)
    time.sleep(WINDOW + 0.2)
    settle(client)
    runtime = client.app.state.registry.get("p")  # type: ignore[attr-defined]
    assert runtime.n_calibration == 1  # only the observed reward
    assert runtime.model.regression_state()["n"].sum() == 4  # all four trained (prequential)
    assert_model_is_log_replay(client)


def test_reward_rules_are_validated(client: TestClient) -> None:
    assert_error(client.post("/policies", json={
        "name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 2, "default_reward": 0.0,
    }), 422)  # fmt: skip
    assert_error(client.post("/policies", json={
        "name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 2,
        "multiple_rewards": "sum",
    }), 422)  # fmt: skip
    assert_error(client.post("/policies", json={
        "name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 2,
        "reward_window_seconds": -1,
    }), 422)  # fmt: skip
    assert client.get("/policies").json() == []


def test_pending_counts_open_and_overdue_windows_and_when_the_oldest_open_one_closes(
    client: TestClient, migrated_url: str
) -> None:
    from datetime import UTC, datetime, timedelta

    from sqlalchemy import update

    create(client, "p", reward_window_seconds=3600.0)
    create(client, "none")
    for i in range(5):
        choose(client, "p", event_id=f"w{i}")
    choose(client, "none", event_id="n0")
    # two decisions made two hours ago: their windows closed, the worker has not settled them
    engine = create_engine(migrated_url)
    now = datetime.now(UTC)
    with engine.begin() as conn:
        conn.execute(update(DecisionRow).where(DecisionRow.event_id.in_(["w0", "w1"]))
                     .values(created_at=now - timedelta(hours=2)))  # fmt: skip
        conn.execute(update(DecisionRow).where(DecisionRow.event_id == "w2")
                     .values(created_at=now - timedelta(minutes=30)))  # fmt: skip
    engine.dispose()
    pending = client.get("/policies/p/pending").json()
    assert pending["window_seconds"] == 3600.0
    assert (pending["open"], pending["overdue"]) == (3, 2)
    oldest = datetime.fromisoformat(pending["oldest_open_decision_at"])
    assert abs((oldest - (now - timedelta(minutes=30))).total_seconds()) < 5  # w2, not w0
    closes = datetime.fromisoformat(pending["next_close_at"])
    assert closes - oldest == timedelta(hours=1)
    assert settle(client) == 2  # the worker settles the overdue ones
    after = client.get("/policies/p/pending").json()
    assert (after["open"], after["overdue"]) == (3, 0)
    none = client.get("/policies/none/pending").json()
    assert none["window_seconds"] is None and (none["open"], none["overdue"]) == (0, 0)
    assert none["next_close_at"] is None
    assert_error(client.get("/policies/nope/pending"), 404, "not_found")
