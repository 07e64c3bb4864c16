"""Named features over HTTP: a policy declares its schema and takes JSON-object contexts."""

from __future__ import annotations

import json
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.service.bandits.test_api import ARMS, assert_error, row_counts

FEATURES = [
    {"name": "price", "type": "numeric"},
    {"name": "color", "type": "categorical", "vocabulary": ["red", "green"]},
    {"name": "user", "type": "hashed", "buckets": 4},
]


def _create(client: TestClient, **extra: Any) -> None:
    body = {"name": "p", "algorithm": "callinucb", "arms": ARMS, "n_features": 7,
            "features": FEATURES, **extra}  # fmt: skip
    response = client.post("/policies", json=body)
    assert response.status_code == 201, response.text


def test_a_policy_with_named_features_takes_objects_and_logs_the_encoded_vector(
    client: TestClient,
) -> None:
    _create(client)
    context = {"price": 2.0, "color": "green", "user": "alice"}
    out = client.post("/choose-arm", json={"policy": "p", "context": context, "event_id": "e1"})
    assert out.status_code == 200, out.text
    client.post("/webhooks/reward", json={"event_id": "e1", "reward": 1.0})
    vector = client.post(
        "/choose-arm", json={"policy": "p", "context": [2.0, 0, 1, 0, 0, 0, 0], "event_id": "v"}
    )
    assert vector.status_code == 200  # a vector still works
    line = json.loads(client.get("/policies/p/log").text.splitlines()[0])
    features = line["c"]["x"]
    assert features["price"] == 2.0 and features["color=green"] == 1.0
    assert sum(v for k, v in features.items() if k.startswith("user#")) == 1.0
    per_arm = {arm: {"price": 1.0} for arm in ARMS}
    assert client.post("/choose-arm", json={"policy": "p", "contexts": per_arm}).status_code == 200


@pytest.mark.parametrize(
    "context",
    [
        {"color": "red"},
        {"price": "2"},
        {"price": 1.0, "colour": "red"},
        {"price": 1e308},
        {"price": 1.0, "color": "re\u0000d"},
        {"price": 1.0, "user": "x" * 201},
    ],
)
def test_a_bad_named_context_is_a_clear_422_that_writes_nothing(
    client: TestClient, migrated_url: str, context: dict[str, Any]
) -> None:
    _create(client)
    before = row_counts(migrated_url)
    assert_error(client.post("/choose-arm", json={"policy": "p", "context": context}), 422)
    assert row_counts(migrated_url) == before


def test_an_object_context_needs_a_declared_schema(client: TestClient) -> None:
    client.post(
        "/policies", json={"name": "v", "algorithm": "linucb", "arms": ARMS, "n_features": 1}
    )
    response = client.post("/choose-arm", json={"policy": "v", "context": {"price": 1.0}})
    assert_error(response, 422)
    assert "declares no features" in response.json()["detail"]


@pytest.mark.parametrize(
    "features",
    [
        [{"name": "a", "type": "numeric"}],  # width 1, n_features 7
        [{"name": "a", "type": "categorical"}],
        [{"name": "a", "type": "hashed"}],
        [{"name": "a", "type": "numeric", "buckets": 3}],
        [{"name": "a", "type": "categorical", "vocabulary": ["x", "x"]}],
        [{"name": "a\u0000", "type": "numeric"}],
    ],
)
def test_a_bad_feature_schema_is_refused_at_creation(
    client: TestClient, features: list[dict[str, Any]]
) -> None:
    body = {"name": "p", "algorithm": "linucb", "arms": ARMS, "n_features": 7, "features": features}
    assert_error(client.post("/policies", json=body), 422)
