"""Arms added to and retired from a live policy, against real databases."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from fastapi.testclient import TestClient

from caldec.service.app import create_app
from tests.service.bandits.test_api import assert_error, choose, create, row_counts
from tests.service.conftest import make_settings

X = [0.1, 0.2, 0.3, 0.4]


def _reward(client: TestClient, event_id: str, reward: float) -> None:
    response = client.post("/webhooks/reward", json={"event_id": event_id, "reward": reward})
    assert response.status_code == 200, response.text


def test_an_added_arm_starts_from_the_prior_and_the_others_keep_what_they_learned(
    client: TestClient, migrated_url: str
) -> None:
    create(client, algorithm="linucb")
    for i in range(30):
        out = choose(client, event_id=f"t{i}")
        _reward(client, f"t{i}", 1.0 if out["arm"] == "a" else 0.0)
    before = {s["arm"]: s for s in choose(client, event_id="before")["scores"]}
    response = client.post("/policies/p/arms", json={"arm": "d"})
    assert response.status_code == 201, response.text
    policy = response.json()
    assert policy["arms"] == ["a", "b", "c", "d"]
    after = {s["arm"]: s for s in choose(client, event_id="after")["scores"]}
    for arm in "abc":
        assert after[arm]["mean"] == before[arm]["mean"] and after[arm]["std"] == before[arm]["std"]
    assert after["d"]["mean"] == 0.0 and after["d"]["std"] > max(s["std"] for s in before.values())
    # the new arm learns, and everything survives a restart
    for i in range(5):
        out = choose(client, event_id=f"d{i}", arms=["d"])
        _reward(client, out["event_id"], 2.0)
    served = {s["arm"]: s for s in choose(client, event_id="served")["scores"]}
    with TestClient(create_app(make_settings(migrated_url))) as restarted:
        again = restarted.post(
            "/choose-arm", json={"policy": "p", "context": X, "event_id": "again"}
        ).json()
    assert {s["arm"]: s["mean"] for s in again["scores"]} == {
        a: s["mean"] for a, s in served.items()
    }


def test_a_retired_arm_is_never_chosen_but_its_pending_reward_is_learned(
    client: TestClient,
) -> None:
    create(client, exploration="epsilon", epsilon=1.0)
    pending = None
    for i in range(40):
        out = choose(client, event_id=f"r{i}")
        if out["arm"] == "b":
            pending = out["event_id"]
            break
    assert pending is not None
    response = client.delete("/policies/p/arms/b")
    assert response.status_code == 200, response.text
    assert response.json()["params"]["retired_arms"] == ["b"]
    for i in range(60):
        out = choose(client, event_id=f"after{i}")
        assert out["arm"] != "b" and out["probability"] == 0.5
        assert [s["arm"] for s in out["scores"]] == ["a", "c"]
    rewards_before = client.get("/policies/p").json()["counts"]["rewards"]
    _reward(client, pending, 1.0)
    assert client.get("/policies/p").json()["counts"]["rewards"] == rewards_before + 1
    assert_error(client.post("/choose-arm", json={"policy": "p", "context": X, "arms": ["b"]}), 422)
    # bringing it back
    assert client.post("/policies/p/arms", json={"arm": "b"}).status_code == 201
    assert client.get("/policies/p").json()["params"]["retired_arms"] == []


def test_bad_arm_changes_are_clear_errors_that_change_nothing(
    client: TestClient, migrated_url: str
) -> None:
    create(client)
    before = row_counts(migrated_url)
    assert_error(client.post("/policies/p/arms", json={"arm": "a"}), 409, "conflict")
    assert_error(client.post("/policies/p/arms", json={"arm": "bad\u0000"}), 422)
    assert_error(client.post("/policies/p/arms", json={"arm": "x" * 101}), 422)
    assert_error(client.post("/policies/nope/arms", json={"arm": "z"}), 404)
    assert_error(client.delete("/policies/p/arms/zzz"), 404, "not_found")
    assert_error(client.delete("/policies/p/arms/a%00"), 404, "not_found")
    assert client.delete("/policies/p/arms/a").status_code == 200
    assert_error(client.delete("/policies/p/arms/a"), 409, "conflict")
    assert client.delete("/policies/p/arms/b").status_code == 200
    assert_error(client.delete("/policies/p/arms/c"), 409, "conflict")  # the last active arm
    after = row_counts(migrated_url)
    assert after["decisions"] == before["decisions"] and after["rewards"] == before["rewards"]
    assert client.get("/policies/p").json()["arms"] == ["a", "b", "c"]


def test_another_server_process_picks_up_an_arm_change_with_the_version(migrated_url: str) -> None:
    from caldec.service.bandits.jobs import sync_from_database

    with (
        TestClient(create_app(make_settings(migrated_url))) as one,
        TestClient(create_app(make_settings(migrated_url))) as two,
    ):
        create(one)
        choose(two, event_id="warm")  # two serves the policy now
        assert one.post("/policies/p/arms", json={"arm": "d"}).status_code == 201
        assert one.delete("/policies/p/arms/a").status_code == 200
        state = two.app.state  # type: ignore[attr-defined]
        sync_from_database(state.session_factory, state.registry)
        for i in range(20):
            out = choose(two, event_id=f"two{i}")
            assert out["arm"] != "a" and [s["arm"] for s in out["scores"]] == ["b", "c", "d"]


@contextmanager
def _two_processes_one_added_d(url: str) -> Iterator[tuple[TestClient, TestClient]]:
    """Two servers on one database: both have served policy ``p``, then one added arm ``d``
    (two has not reloaded since)."""
    with (
        TestClient(create_app(make_settings(url))) as one,
        TestClient(create_app(make_settings(url))) as two,
    ):
        create(one)
        choose(two, event_id="warm")
        assert one.post("/policies/p/arms", json={"arm": "d"}).status_code == 201
        yield one, two


def test_two_processes_adding_arms_build_on_each_others_versions(migrated_url: str) -> None:
    """Process two has not seen process one's arm when it adds its own: it reloads first, so
    the stored model always has one regression per listed arm (a restart loads it)."""
    with _two_processes_one_added_d(migrated_url) as (one, two):
        response = two.post("/policies/p/arms", json={"arm": "e"})
        assert response.status_code == 201, response.text
        assert response.json()["arms"] == ["a", "b", "c", "d", "e"]
        out = choose(two, event_id="five")
        assert [s["arm"] for s in out["scores"]] == ["a", "b", "c", "d", "e"]
    with TestClient(create_app(make_settings(migrated_url))) as restarted:
        assert restarted.get("/policies/p").json()["status"] == "serving"
        assert len(choose(restarted, event_id="after")["scores"]) == 5


def test_a_reward_for_an_arm_this_process_has_not_loaded_yet_is_learned(
    migrated_url: str,
) -> None:
    with _two_processes_one_added_d(migrated_url) as (one, two):
        out = choose(one, event_id="new-arm", arms=["d"])
        response = two.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": 1.0})
        assert response.status_code == 200, response.text
        assert len(choose(two, event_id="two-sees-d")["scores"]) == 4
