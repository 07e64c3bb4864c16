"""The HTTP API against real SQLite files and real PostgreSQL databases."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select

from caldec.service.bandits.tables import DecisionRow, ModelVersionRow, PolicyRow, RewardRow
from tests.service.conftest import fetch_all

D = 4
ARMS = ["a", "b", "c"]


def create(
    client: TestClient, name: str = "p", algorithm: str = "callinucb", **params: Any
) -> dict[str, Any]:
    body = {"name": name, "algorithm": algorithm, "arms": ARMS, "n_features": D, **params}
    response = client.post("/policies", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def choose(
    client: TestClient, policy: str = "p", context: list[float] | None = None, **extra: Any
) -> dict[str, Any]:
    body: dict[str, Any] = {"policy": policy, **extra}
    if "contexts" not in extra:
        body["context"] = context or [0.1, 0.2, 0.3, 0.4]
    response = client.post("/choose-arm", json=body)
    assert response.status_code == 200, response.text
    return response.json()


def row_counts(url: str) -> dict[str, int]:
    engine = create_engine(url)
    with engine.connect() as conn:
        counts = {
            table.__tablename__: int(conn.scalar(select(func.count()).select_from(table)) or 0)
            for table in (PolicyRow, DecisionRow, RewardRow, ModelVersionRow)
        }
    engine.dispose()
    return counts


def assert_error(response: Any, status: int, type_: str | None = None) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"type", "detail"} and body["detail"]
    if type_ is not None:
        assert body["type"] == type_


def test_create_list_and_get_policies(client: TestClient) -> None:
    created = create(client, "banner", n_features=D)
    assert created["model_version"] == 1 and created["params"]["calibration_fraction"] == 0.2
    create(client, "plain", algorithm="linucb", alpha=0.5)
    names = [p["name"] for p in client.get("/policies").json()]
    assert names == ["banner", "plain"]
    plain = client.get("/policies/plain").json()
    assert plain["params"]["alpha"] == 0.5 and plain["params"]["calibration_fraction"] == 0.0
    assert plain["counts"] == {
        "decisions": 0,
        "rewards": 0,
        "calibration_rewards": 0,
        "training_rewards": 0,
        "quarantined_rewards": 0,
    }
    assert plain["status"] == "serving"
    assert_error(client.get("/policies/nope"), 404, "not_found")


def test_choose_arm_logs_the_decision_with_its_scores(
    client: TestClient, migrated_url: str
) -> None:
    create(client)
    out = choose(client, event_id="evt-1")
    assert out["event_id"] == "evt-1" and out["arm"] in ARMS and out["model_version"] == 1
    assert [s["arm"] for s in out["scores"]] == ARMS
    for s in out["scores"]:
        assert s["ucb"] == pytest.approx(s["mean"] + 1.0 * s["std"])
    per_arm = choose(client, contexts={a: [float(i), 0, 0, 1] for i, a in enumerate(ARMS)})
    assert per_arm["event_id"] != "evt-1"
    columns = (DecisionRow.event_id, DecisionRow.arm, DecisionRow.scores, DecisionRow.probabilities)
    rows = fetch_all(migrated_url, select(*columns))
    assert {r.event_id for r in rows} == {"evt-1", per_arm["event_id"]}
    logged = next(r for r in rows if r.event_id == "evt-1")
    shown = [{k: v for k, v in s.items() if k != "probability"} for s in out["scores"]]
    assert logged.arm == out["arm"] and logged.scores == shown
    assert logged.probabilities == [s["probability"] for s in out["scores"]]


def test_rewards_train_the_policy_and_are_idempotent(client: TestClient) -> None:
    create(client, "lin", algorithm="linucb", alpha=0.0)
    x = [1.0, 0.0, 0.0, 0.0]
    first = choose(client, "lin", x)
    assert all(s["mean"] == 0.0 for s in first["scores"])
    ok = client.post("/webhooks/reward", json={"event_id": first["event_id"], "reward": 2.0})
    assert ok.status_code == 200 and ok.json()["accepted"] == 1
    again = client.post("/webhooks/reward", json={"event_id": first["event_id"], "reward": 2.0})
    assert again.status_code == 200 and again.json()["duplicates"] == 1
    after = choose(client, "lin", x)
    chosen = next(s for s in after["scores"] if s["arm"] == first["arm"])
    assert chosen["mean"] == pytest.approx(2.0 / (1.0 + 1.0))  # ridge 1: theta = 2 / (1 + 1)
    assert after["arm"] == first["arm"]
    counts = client.get("/policies/lin").json()["counts"]
    assert counts["rewards"] == 1 and counts["training_rewards"] == 1 and counts["decisions"] == 2


@pytest.mark.parametrize("calibration", ["prequential", "holdout"])
def test_every_reward_trains_the_regression_and_is_a_calibration_point(
    client: TestClient, calibration: str
) -> None:
    create(client, "cal", calibration=calibration, calibration_fraction=0.5)
    outcomes = [choose(client, "cal", [1.0, 0.0, 0.0, 0.0], event_id=f"e{i}") for i in range(20)]
    assert all(o["scores"][0]["forecast_std"] > 0 for o in outcomes)
    before = choose(client, "cal", [1.0, 0.0, 0.0, 0.0])["scores"]
    results = client.post(
        "/webhooks/reward",
        json={"events": [{"event_id": o["event_id"], "reward": 5.0} for o in outcomes]},
    ).json()["results"]
    assert {r["used_for"] for r in results} == {"both"}
    after = choose(client, "cal", [1.0, 0.0, 0.0, 0.0])["scores"]
    assert [s["mean"] for s in after] != [s["mean"] for s in before]
    counts = client.get("/policies/cal").json()["counts"]
    assert counts["calibration_rewards"] == 20 and counts["training_rewards"] == 20


def test_events_a_legacy_holdout_policy_withheld_stay_withheld(
    client: TestClient, migrated_url: str
) -> None:
    """Before migration 0005 a holdout policy kept some events out of the regression for ever
    (``decisions.is_calibration``); their rewards still never train it, so replaying an old
    log rebuilds the model it built."""
    create(client, "old", calibration="holdout")
    held = choose(client, "old", [1.0, 0.0, 0.0, 0.0], event_id="legacy-1")
    engine = create_engine(migrated_url)
    with engine.begin() as conn:
        conn.execute(
            DecisionRow.__table__.update()
            .where(DecisionRow.event_id == "legacy-1")
            .values(is_calibration=True)
        )
    engine.dispose()
    before = choose(client, "old", [1.0, 0.0, 0.0, 0.0])["scores"]
    result = client.post("/webhooks/reward", json={"event_id": held["event_id"], "reward": 5.0})
    assert result.json()["results"][0]["used_for"] == "calibration"
    unchanged = choose(client, "old", [1.0, 0.0, 0.0, 0.0])["scores"]
    assert [s["mean"] for s in unchanged] == [s["mean"] for s in before]
    counts = client.get("/policies/old").json()["counts"]
    assert counts["training_rewards"] == 0 and counts["calibration_rewards"] == 0


def test_a_binary_policy_refuses_rewards_other_than_0_and_1(
    client: TestClient, migrated_url: str
) -> None:
    create(client, "bin", reward_type="binary")
    out = choose(client, "bin")
    before = row_counts(migrated_url)
    bad = client.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": 0.5})
    assert_error(bad, 422, "invalid_input")
    assert row_counts(migrated_url) == before
    ok = client.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": 1.0})
    assert ok.status_code == 200
    assert_error(
        client.post(
            "/policies",
            json={"name": "bin2", "algorithm": "callinucb", "arms": ARMS, "n_features": D,
                  "reward_type": "binary", "reward_window_seconds": 5, "default_reward": 0.5},
        ),
        422,
    )  # fmt: skip


BAD_CHOOSE = [
    ({"policy": "p", "context": [0.1, 0.2]}, 422),
    ({"policy": "p", "context": [0.1, 0.2, 0.3, float("nan")]}, 422),
    ({"policy": "p", "context": [0.1, 0.2, 0.3, float("inf")]}, 422),
    ({"policy": "nope", "context": [0.1, 0.2, 0.3, 0.4]}, 404),
    ({"policy": "p", "contexts": {"a": [0.0] * D, "b": [0.0] * D, "zz": [0.0] * D}}, 422),
    ({"policy": "p", "contexts": {"a": [0.0] * D, "b": [0.0] * D}}, 422),
    ({"policy": "p", "contexts": {"a": [0.0] * D, "b": [0.0] * D, "c": [0.0] * 3}}, 422),
    ({"policy": "p"}, 422),
    ({"policy": "p", "context": [0.0] * D, "contexts": {"a": [0.0] * D}}, 422),
    ({"policy": "p", "context": ["x", 0, 0, 0]}, 422),
    ({"policy": "p", "context": [0.0] * D, "event_id": "has space"}, 422),
    ({"policy": "p", "context": [0.0] * D, "unknown_field": 1}, 422),
]


@pytest.mark.parametrize(("body", "status"), BAD_CHOOSE)
def test_bad_choose_arm_input_is_a_4xx_and_writes_nothing(
    client: TestClient, migrated_url: str, body: dict[str, Any], status: int
) -> None:
    create(client)
    before = row_counts(migrated_url)
    import json

    response = client.post(
        "/choose-arm",
        content=json.dumps(body, allow_nan=True),
        headers={"content-type": "application/json"},
    )
    assert_error(response, status)
    assert row_counts(migrated_url) == before


def test_bad_reward_input_is_a_4xx_and_changes_nothing(
    client: TestClient, migrated_url: str
) -> None:
    create(client, "lin", algorithm="linucb")
    done = choose(client, "lin")
    client.post("/webhooks/reward", json={"event_id": done["event_id"], "reward": 1.0})
    fresh = choose(client, "lin")
    probe = [0.1, 0.2, 0.3, 0.4]
    state_before = client.post("/choose-arm", json={"policy": "lin", "context": probe}).json()[
        "scores"
    ]
    before = row_counts(migrated_url)
    cases = [  # FRESH: a decision without reward; DONE: one rewarded 1.0
        ('{"event_id": "FRESH", "reward": NaN}', 422),
        ('{"event_id": "FRESH", "reward": Infinity}', 422),
        ('{"event_id": "FRESH"}', 422),
        ('{"event_id": "nope", "reward": 1.0}', 404),
        ('{"event_id": "DONE", "reward": 3.0}', 409),
        # batches are all or nothing: one bad event rejects the good one too
        (
            '{"events": [{"event_id": "FRESH", "reward": 1}, {"event_id": "nope", "reward": 1}]}',
            404,
        ),
        (
            '{"events": [{"event_id": "FRESH", "reward": 1}, {"event_id": "DONE", "reward": 9}]}',
            409,
        ),
        (
            '{"events": [{"event_id": "FRESH", "reward": 1}, {"event_id": "FRESH", "reward": 2}]}',
            409,
        ),
        ('{"events": []}', 422),
        ("not json", 422),
    ]
    for body, status in cases:
        body = body.replace("FRESH", fresh["event_id"]).replace("DONE", done["event_id"])
        response = client.post(
            "/webhooks/reward", content=body, headers={"content-type": "application/json"}
        )
        assert_error(response, status)
    state_after = client.post("/choose-arm", json={"policy": "lin", "context": probe}).json()[
        "scores"
    ]
    assert state_after == state_before
    assert row_counts(migrated_url)["rewards"] == before["rewards"]


BAD_POLICIES = [
    {"name": "x", "algorithm": "linucb", "arms": [], "n_features": 2},
    {"name": "x", "algorithm": "linucb", "arms": ["a", "a"], "n_features": 2},
    {"name": "x", "algorithm": "thompson", "arms": ["a"], "n_features": 2},
    {"name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 0},
    {"name": "x y", "algorithm": "linucb", "arms": ["a"], "n_features": 2},
    {"name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 2, "alpha": -1},
    {"name": "x", "algorithm": "linucb", "arms": ["a"], "n_features": 2, "ridge": 0},
    {"name": "x", "algorithm": "linucb", "arms": [str(i) for i in range(1000)], "n_features": 100},
]


@pytest.mark.parametrize("body", BAD_POLICIES)
def test_bad_policies_are_rejected(
    client: TestClient, migrated_url: str, body: dict[str, Any]
) -> None:
    before = row_counts(migrated_url)
    assert_error(client.post("/policies", json=body), 422, "validation_error")
    assert row_counts(migrated_url) == before


def test_duplicate_policy_and_event_ids_are_conflicts(
    client: TestClient, migrated_url: str
) -> None:
    create(client)
    assert_error(
        client.post(
            "/policies", json={"name": "p", "algorithm": "linucb", "arms": ["a"], "n_features": 1}
        ),
        409,
        "conflict",
    )
    choose(client, event_id="same")
    before = row_counts(migrated_url)
    assert_error(
        client.post("/choose-arm", json={"policy": "p", "context": [0.0] * D, "event_id": "same"}),
        409,
        "conflict",
    )
    assert row_counts(migrated_url) == before


def test_oversized_bodies_are_413(client: TestClient, migrated_url: str) -> None:
    create(client)
    before = row_counts(migrated_url)
    huge = '{"policy": "p", "context": [' + ",".join(["0.5"] * 400_000) + "]}"
    assert_error(
        client.post("/choose-arm", content=huge, headers={"content-type": "application/json"}),
        413,
        "payload_too_large",
    )

    def chunks():  # no Content-Length: the limit applies while streaming
        yield b'{"events": ['
        for i in range(60_000):
            yield b'{"event_id": "e%d", "reward": 1.0},' % i
        yield b'{"event_id": "x", "reward": 1.0}]}'

    assert_error(
        client.post(
            "/webhooks/reward", content=chunks(), headers={"content-type": "application/json"}
        ),
        413,
    )
    assert row_counts(migrated_url) == before


def test_plain_curl_bodies_without_json_content_type_are_accepted(client: TestClient) -> None:
    create(client)
    response = client.post(
        "/choose-arm",
        content='{"policy": "p", "context": [0, 0, 0, 1]}',
        headers={"content-type": "application/x-www-form-urlencoded"},
    )
    assert response.status_code == 200


def test_health_and_unknown_routes(client: TestClient) -> None:
    health = client.get("/healthz").json()
    assert health["status"] == "ok" and health["role"] == "single" and health["pid"] > 0
    assert client.get("/livez").status_code == 200
    assert_error(client.get("/no-such-route"), 404)
    assert_error(client.get("/choose-arm"), 405)


def test_rewards_too_large_to_square_are_refused_and_change_nothing(
    client: TestClient, migrated_url: str
) -> None:
    """The noise estimate sums r^2: a reward near 1e200 would make it NaN for good."""
    create(client, "big")
    out = choose(client, "big")
    before = row_counts(migrated_url)
    scores = choose(client, "big")["scores"]
    for reward in (1e13, -1e13, 1e200, 1e308):
        bad = client.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": reward})
        assert_error(bad, 422, "validation_error")
    after = row_counts(migrated_url)
    assert after["rewards"] == before["rewards"] == 0
    assert [s["ucb"] for s in choose(client, "big")["scores"]] == [s["ucb"] for s in scores]
