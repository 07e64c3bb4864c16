"""A policy's lifecycle (rollback, reset), one logged event read back, and a retried
/choose-arm answered from the log, on real databases."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from caldec.service.app import create_app
from tests.service.bandits.test_api import ARMS, D, assert_error, choose, create, row_counts
from tests.service.bandits.test_quotas import PROBE, _feed, _probe, _refit_accepted
from tests.service.conftest import make_settings


@pytest.mark.parametrize("decision_log", ["auto", "off"])
def test_a_retried_choose_arm_returns_the_stored_decision_and_another_body_is_409(
    migrated_url: str, decision_log: str
) -> None:
    with TestClient(create_app(make_settings(migrated_url, decision_log=decision_log))) as client:
        create(client, "p", exploration="softmax", temperature=0.5)
        first = client.post("/choose-arm", json={"policy": "p", "context": PROBE, "event_id": "e1"})
        assert first.status_code == 200
        _feed(client, "p", 30, seed=1)  # the model moves on: deciding again would differ
        before = row_counts(migrated_url)
        again = client.post("/choose-arm", json={"policy": "p", "context": PROBE, "event_id": "e1"})
        assert again.status_code == 200 and again.json() == first.json()
        assert again.headers["x-caldec-replayed"] == "true"
        assert row_counts(migrated_url) == before  # nothing logged twice
        other = client.post(
            "/choose-arm", json={"policy": "p", "context": [0.0] * D, "event_id": "e1"}
        )
        assert_error(other, 409, "conflict")
        narrower = client.post(
            "/choose-arm",
            json={"policy": "p", "context": PROBE, "event_id": "e1", "arms": ["a", "b"]},
        )
        assert_error(narrower, 409, "conflict")
        assert row_counts(migrated_url) == before


def test_an_event_reads_back_with_its_decision_and_reward(client: TestClient) -> None:
    create(client, "p")
    out = choose(client, "p", PROBE, event_id="e1")
    assert (
        client.post("/webhooks/reward", json={"event_id": "e1", "reward": 0.75}).status_code == 200
    )
    choose(client, "p", PROBE, event_id="e2")
    event = client.get("/events/e1").json()
    assert event["kind"] == "decision" and event["policy"] == "p"
    assert event["arm"] == out["arm"] and event["probability"] == out["probability"]
    assert event["scores"] == out["scores"] and event["context"] == PROBE
    assert event["reward"]["reward"] == 0.75 and event["reward"]["source"] == "webhook"
    assert client.get("/events/e2").json()["reward"] is None
    assert_error(client.get("/events/nope"), 404, "not_found")
    assert_error(client.get("/events/bad%00id"), 404, "not_found")


def test_rollback_serves_the_stored_version_again_and_survives_a_restart(
    migrated_url: str,
) -> None:
    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as client:
        prior, refit = _refit_accepted(client, "cal")  # version 2: no reward after it yet
        _feed(client, "cal", 60, seed=1)
        assert _probe(client, "cal") != refit
        back = client.post("/policies/cal/rollback", json={"version": 2})
        assert back.status_code == 200, back.text
        assert back.json()["model_version"] == 3
        assert _probe(client, "cal") == refit
        # a refit uses only rewards the served model learned: none since the rollback yet
        too_soon = client.post("/policies/cal/refit")
        assert too_soon.status_code == 409 and "only 0 calibration rewards" in too_soon.text
        versions = client.get("/policies/cal/versions").json()
        assert versions[-1]["reason"] == "rollback"
        assert versions[-1]["metrics"]["to_version"] == 2
        assert versions[-1]["metrics"]["from_version"] == 2
    with TestClient(create_app(settings)) as client:  # the rewards in between stay unlearned
        assert _probe(client, "cal") == refit
        assert client.post("/policies/cal/reset").json()["model_version"] == 4
        assert _probe(client, "cal") == prior
        assert client.post("/policies/cal/rollback", json={"version": 3}).status_code == 200
        assert _probe(client, "cal") == refit  # a rollback can be rolled back


def test_rollback_gives_arms_added_since_their_prior(client: TestClient) -> None:
    create(client, "p", algorithm="linucb")
    _feed(client, "p", 40, seed=0)
    assert client.post("/policies/p/arms", json={"arm": "d"}).status_code == 201
    fresh = choose(client, "p", PROBE)["scores"][-1]
    _feed(client, "p", 10, seed=1)
    assert client.post("/policies/p/rollback", json={"version": 1}).status_code == 200
    scores = choose(client, "p", PROBE)["scores"]
    assert [s["arm"] for s in scores] == [*ARMS, "d"]
    assert scores[-1]["mean"] == fresh["mean"] == 0.0 and scores[-1]["std"] == fresh["std"]


def test_bad_rollbacks_are_4xx_and_change_nothing(client: TestClient, migrated_url: str) -> None:
    create(client, "p")
    probe = _probe(client, "p")
    rows = row_counts(migrated_url)
    assert_error(client.post("/policies/p/rollback", json={"version": 9}), 404, "not_found")
    assert_error(client.post("/policies/p/rollback", json={"version": 1}), 409, "conflict")
    for bad in ({"version": 0}, {"version": 1e308}, {"version": "1"}, {}, {"version": 1, "x": 1}):
        assert_error(client.post("/policies/p/rollback", json=bad), 422, "validation_error")
    assert_error(client.post("/policies/nope/rollback", json={"version": 1}), 404, "not_found")
    assert_error(client.post("/policies/nope/reset"), 404, "not_found")
    assert row_counts(migrated_url) == rows
    assert _probe(client, "p") == probe


def test_stats_count_decisions_rewards_and_arm_shares_per_bucket(
    client: TestClient, migrated_url: str
) -> None:
    create(client, "p")
    outs = [choose(client, "p", PROBE, event_id=f"s{i}") for i in range(12)]
    for i, out in enumerate(outs[:8]):  # 8 of the 12 rewarded, reward i
        body = {"event_id": out["event_id"], "reward": float(i)}
        assert client.post("/webhooks/reward", json=body).status_code == 200
    stats = client.get("/policies/p/stats", params={"bucket": "minute"}).json()
    assert len(stats["buckets"]) >= 24 * 60 and stats["arms"] == ARMS
    total = {
        k: sum(b[k] for b in stats["buckets"]) for k in ("decisions", "rewarded", "reward_sum")
    }
    assert total == {"decisions": 12, "rewarded": 8, "reward_sum": float(sum(range(8)))}
    by_arm: dict[str, int] = {}
    for b in stats["buckets"]:
        for arm, cell in b["by_arm"].items():
            by_arm[arm] = by_arm.get(arm, 0) + cell["decisions"]
    chosen: dict[str, int] = {}
    for out in outs:
        chosen[out["arm"]] = chosen.get(out["arm"], 0) + 1
    assert by_arm == chosen
    busy = [b for b in stats["buckets"] if b["rewarded"]]
    assert all(b["reward_mean"] == b["reward_sum"] / b["rewarded"] for b in busy)
    day = client.get("/policies/p/stats", params={"bucket": "day"}).json()
    assert sum(b["decisions"] for b in day["buckets"]) == 12 and len(day["buckets"]) <= 2
    past = client.get("/policies/p/stats", params={"to": "2020-01-01T00:00:00Z"}).json()
    assert sum(b["decisions"] for b in past["buckets"]) == 0
    wide = {"from": "2000-01-01T00:00:00Z", "bucket": "minute"}
    assert_error(client.get("/policies/p/stats", params=wide), 422, "invalid_input")
    backwards = {"from": "2021-01-01T00:00:00Z", "to": "2020-01-01T00:00:00Z"}
    assert_error(client.get("/policies/p/stats", params=backwards), 422)
    assert_error(client.get("/policies/p/stats", params={"bucket": "week"}), 422)
    for edge in ({"to": "0001-01-01T00:00:00Z"}, {"from": "9999-12-31T23:00:00-05:00"}):
        assert_error(client.get("/policies/p/stats", params=edge), 422)
    assert_error(client.get("/policies/nope/stats"), 404, "not_found")


def test_an_archived_policy_decides_nothing_but_keeps_its_log_and_learns_late_rewards(
    migrated_url: str,
) -> None:
    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as client:
        create(client, "p")
        create(client, "q")
        out = choose(client, "p", PROBE, event_id="before")
        archived = client.post("/policies/p/archive")
        assert archived.status_code == 200 and archived.json()["status"] == "archived"
        refused = client.post("/choose-arm", json={"policy": "p", "context": PROBE})
        assert_error(refused, 409, "conflict")
        assert "unarchive" in refused.json()["detail"]
        late = client.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": 1.0})
        assert late.status_code == 200 and late.json()["results"][0]["status"] == "recorded"
        assert client.get("/policies/p").json()["counts"]["rewards"] == 1
        assert [p["name"] for p in client.get("/policies").json()] == ["q"]
        listed = client.get("/policies", params={"archived": "true"}).json()
        assert {p["name"]: p["status"] for p in listed} == {"p": "archived", "q": "serving"}
        assert_error(client.post("/policies/p/archive"), 409, "conflict")
        assert client.get("/policies/p/versions").json()[-1]["reason"] == "archive"
    with TestClient(create_app(settings)) as client:  # it stays archived across a restart
        assert_error(client.post("/choose-arm", json={"policy": "p", "context": PROBE}), 409)
        assert client.post("/policies/p/unarchive").json()["status"] == "serving"
        assert choose(client, "p", PROBE)["arm"] in ARMS
