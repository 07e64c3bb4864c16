"""Hybrid policies (arms described by features) through the API, against real databases."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from caldec.service.app import create_app
from tests.service.bandits.test_api import assert_error, row_counts
from tests.service.conftest import make_settings

D, M, ARMS = 3, 2, 12
RNG = np.random.default_rng(5)
SHARED = RNG.normal(size=(D, M))  # the known truth: r = x^T SHARED w_arm + noise
FEATURES = RNG.normal(size=(ARMS + 1, M)).round(3)
NAMES = [f"item{i}" for i in range(ARMS)]
TRUE_FEATURES = {**dict(zip(NAMES, FEATURES, strict=False)), "fresh": FEATURES[-1]}


def _create(client: TestClient, **params: Any) -> dict[str, Any]:
    body = {
        "name": "h", "algorithm": "linucb", "arms": NAMES, "n_features": D, "model": "hybrid",
        "arm_features": {a: FEATURES[i].tolist() for i, a in enumerate(NAMES)},
        "exploration": "epsilon", "epsilon": 1.0, **params,
    }  # fmt: skip
    response = client.post("/policies", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def _learn(client: TestClient, n: int, noise: float = 0.1, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = rng.normal(size=D)
        out = client.post("/choose-arm", json={"policy": "h", "context": x.tolist()}).json()
        w = TRUE_FEATURES[out["arm"]]
        reward = float(x @ SHARED @ w + noise * rng.normal())
        sent = client.post("/webhooks/reward", json={"event_id": out["event_id"], "reward": reward})
        assert sent.status_code == 200, sent.text


def _means(client: TestClient, x: np.ndarray) -> dict[str, float]:
    out = client.post("/choose-arm", json={"policy": "h", "context": x.tolist()}).json()
    return {s["arm"]: s["mean"] for s in out["scores"]}


def test_a_new_arm_is_scored_from_its_features_and_a_restart_keeps_them(
    client: TestClient, migrated_url: str
) -> None:
    """A known bilinear truth: after rewards of twelve arms, an arm added with features gets
    forecasts near x^T W w_new before its first reward (a disjoint arm would say 0)."""
    _create(client)
    _learn(client, 400)
    new_arm = {"arm": "fresh", "features": FEATURES[-1].tolist()}
    added = client.post("/policies/h/arms", json=new_arm)
    assert added.status_code == 201, added.text
    assert added.json()["params"]["arm_features"][-1] == FEATURES[-1].tolist()
    contexts = np.random.default_rng(9).normal(size=(20, D))
    truth = contexts @ SHARED @ FEATURES[-1]
    forecast = np.array([_means(client, x)["fresh"] for x in contexts])
    assert np.sqrt(np.mean((forecast - truth) ** 2)) < 0.25 * np.sqrt(np.mean(truth**2))
    # new features for an arm: later scores use them, and a restarted server serves them
    described = client.put("/policies/h/arms/fresh/features", json={"features": [0.0, 0.0]})
    assert described.status_code == 200, described.text
    x = contexts[0]
    now = _means(client, x)
    assert now["fresh"] == pytest.approx(0.0, abs=1e-9)  # no own part learned, zero features
    with TestClient(create_app(make_settings(migrated_url))) as restarted:
        again = restarted.post("/choose-arm", json={"policy": "h", "context": x.tolist()}).json()
    assert {s["arm"]: s["mean"] for s in again["scores"]} == now


def test_a_calibrated_hybrid_policy_refits_its_recalibrator(client: TestClient) -> None:
    """CalLinUCB over the hybrid forecast: rewards three times noisier than the unit noise it
    assumes; a refit on the logged forecasts is accepted and widens the bound."""
    _create(client, algorithm="callinucb", estimate_noise=False, refit_every_n=10_000)
    _learn(client, 300, noise=3.0)
    refit = client.post("/policies/h/refit")
    assert refit.status_code == 200, refit.text
    assert refit.json()["accepted"] is True, refit.json()
    policy = client.get("/policies/h").json()
    assert policy["recalibrated"] is True
    out = client.post("/choose-arm", json={"policy": "h", "context": [1.0, 0.0, 0.0]}).json()
    widths = [(s["ucb"] - s["expected"]) / s["std"] for s in out["scores"]]
    assert min(widths) > 2.0  # about 3: the rewards spread three times as wide as forecast


@pytest.mark.parametrize(
    ("change", "status"),
    [
        ({"arm_features": None}, 422),  # hybrid needs them
        ({"arm_features": {a: [1.0, 2.0] for a in NAMES[:-1]}}, 422),  # one arm missing
        ({"arm_features": {**{a: [1.0, 2.0] for a in NAMES}, "ghost": [0.0, 0.0]}}, 422),
        ({"arm_features": {**{a: [1.0, 2.0] for a in NAMES}, NAMES[0]: [1.0]}}, 422),  # uneven
        ({"arm_features": {**{a: [1.0, 2.0] for a in NAMES}, NAMES[0]: [1e308, 0.0]}}, 422),
        ({"arm_features": {**{a: [1.0, 2.0] for a in NAMES}, NAMES[0]: ["x", 0.0]}}, 422),
        ({"arm_features": {**{a: [1.0, 2.0] for a in NAMES}, "a\x00b": [0.0, 0.0]}}, 422),
        ({"model": "disjoint"}, 422),  # features for a disjoint policy
        ({"model": "bilinear"}, 422),
        ({"n_features": 10, "arms": ["x"], "arm_features": {"x": [1.0] * 256}}, 422),  # d m > 2048
        ({"n_features": 40, "arm_features": {a: [1.0] * 256 for a in NAMES}}, 422),  # memory
    ],
)
def test_bad_hybrid_policies_are_refused_and_change_nothing(
    client: TestClient, migrated_url: str, change: dict[str, Any], status: int
) -> None:
    before = row_counts(migrated_url)
    body = {
        "name": "h", "algorithm": "linucb", "arms": NAMES, "n_features": D, "model": "hybrid",
        "arm_features": {a: FEATURES[i].tolist() for i, a in enumerate(NAMES)}, **change,
    }  # fmt: skip
    if body["arm_features"] is None:
        del body["arm_features"]
    assert_error(client.post("/policies", json=body), status)
    assert row_counts(migrated_url) == before


def test_bad_arm_descriptions_are_refused_and_change_nothing(
    client: TestClient, migrated_url: str
) -> None:
    _create(client)
    _learn(client, 20)
    client.post("/policies", json={"name": "d", "algorithm": "linucb", "arms": ["a", "b"],
                                   "n_features": D})  # fmt: skip
    scores = _means(client, np.ones(D))
    before = row_counts(migrated_url)
    bad: list[tuple[str, str, Any, int]] = [
        ("post", "/policies/h/arms", {"arm": "new"}, 422),  # a hybrid arm needs features
        ("post", "/policies/h/arms", {"arm": "new", "features": [1.0]}, 422),
        ("post", "/policies/h/arms", {"arm": "new", "features": [1e308, 1.0]}, 422),
        ("post", "/policies/h/arms", '{"arm": "new", "features": [NaN, 1.0]}', 422),
        ("post", "/policies/h/arms", {"arm": NAMES[0], "features": [1.0, 1.0]}, 409),
        ("post", "/policies/d/arms", {"arm": "c", "features": [1.0, 1.0]}, 422),  # disjoint
        ("put", "/policies/h/arms/ghost/features", {"features": [1.0, 1.0]}, 404),
        ("put", f"/policies/h/arms/{NAMES[0]}/features", {"features": [1.0, 2.0, 3.0]}, 422),
        ("put", f"/policies/h/arms/{NAMES[0]}/features", {"features": []}, 422),
        ("put", "/policies/d/arms/a/features", {"features": [1.0, 1.0]}, 422),
        ("put", "/policies/nope/arms/a/features", {"features": [1.0, 1.0]}, 404),
    ]
    for method, path, body, status in bad:
        if isinstance(body, str):
            headers = {"content-type": "application/json"}
            response = client.request(method.upper(), path, content=body, headers=headers)
        else:
            response = client.request(method.upper(), path, json=body)
        assert_error(response, status)
    # only the disjoint policy "d" was added (its initial version), nothing else
    assert row_counts(migrated_url) == before
    assert _means(client, np.ones(D)) == scores


def test_rollback_reset_and_another_process_keep_todays_arm_features(migrated_url: str) -> None:
    """Arm features are the policy's description (its stored parameters): a rollback to a
    version from before an arm was added or described, a reset, and another server process
    all score the arms with today's features."""
    from caldec.service.bandits.jobs import sync_from_database

    with (
        TestClient(create_app(make_settings(migrated_url))) as one,
        TestClient(create_app(make_settings(migrated_url))) as two,
    ):
        _create(one)
        _learn(one, 100)
        x = np.array([0.4, -0.3, 1.0])
        _means(two, x)  # two serves the policy now
        added = one.post("/policies/h/arms", json={"arm": "fresh", "features": [0.3, 0.3]})
        assert added.status_code == 201, added.text
        before_described = _means(one, x)
        described = one.put(f"/policies/h/arms/{NAMES[0]}/features", json={"features": [2, 2]})
        assert described.status_code == 200, described.text
        state = two.app.state  # type: ignore[attr-defined]
        sync_from_database(state.session_factory, state.registry)
        assert _means(two, x) == _means(one, x)
        versions = one.get("/policies/h/versions").json()
        added_version = next(v["version"] for v in versions if v["reason"] == "arms")
        described_means = _means(one, x)
        # the version from before item0 was described, with its 100 rewards: rolled back to,
        # it is served with today's features, so it is the described model exactly
        rolled = one.post("/policies/h/rollback", json={"version": added_version})
        assert rolled.status_code == 200, rolled.text
        after = _means(one, x)
        assert after == pytest.approx(described_means, rel=1e-9, abs=1e-12)
        assert after[NAMES[0]] != pytest.approx(before_described[NAMES[0]], rel=1e-3)
        rolled = one.post("/policies/h/rollback", json={"version": 1})
        assert rolled.status_code == 200, rolled.text
        prior = _means(one, x)  # version 1: nothing learned, today's arms
        assert set(prior) == {*NAMES, "fresh"} and all(v == 0.0 for v in prior.values())
        _learn(one, 50, seed=1)
        assert one.post("/policies/h/reset").status_code == 200
        params = one.get("/policies/h").json()["params"]
        assert params["arm_features"][0] == [2.0, 2.0] and len(params["arm_features"]) == 13
        _learn(one, 100, seed=2)  # a reset model learns through today's features
        means = _means(one, x)
        assert means["fresh"] != 0.0  # scored through the shared part


def test_a_hybrid_candidate_is_evaluated_on_a_policys_log(client: TestClient) -> None:
    """POST /policies/{name}/evaluations takes hybrid candidates: on a hybrid policy's log
    they borrow its arm features; on a disjoint policy's log they must bring their own."""
    import time

    _create(client, exploration="epsilon", epsilon=0.5)
    _learn(client, 150)
    candidates = [
        {"name": "hybrid", "algorithm": "linucb", "model": "hybrid"},
        {"name": "disjoint", "algorithm": "linucb"},
    ]
    response = client.post(
        "/policies/h/evaluations", json={"candidates": candidates, "bootstrap_resamples": 50}
    )
    assert response.status_code == 202, response.text
    job = response.json()
    deadline = time.monotonic() + 60
    while (job := client.get(f"/policies/h/evaluations/{job['id']}").json())["status"] not in (
        "done", "failed"
    ) and time.monotonic() < deadline:  # fmt: skip
        time.sleep(0.1)
    assert job["status"] == "done", job
    results = {c["name"]: c for c in job["result"]["candidates"]}
    assert results["hybrid"]["params"]["model"] == "hybrid"
    assert len(results["hybrid"]["params"]["arm_features"]) == ARMS
    for result in results.values():
        ips = result["estimates"]["ips"]
        assert ips["low"] <= ips["value"] <= ips["high"]
    # a disjoint policy has no features to lend; a candidate's own must cover every arm
    client.post("/policies", json={"name": "d", "algorithm": "linucb", "arms": ["a", "b"],
                                   "n_features": D})  # fmt: skip
    lone = {"name": "x", "algorithm": "linucb", "model": "hybrid"}
    assert_error(client.post("/policies/d/evaluations", json={"candidates": [lone]}), 422)
    wrong = {**lone, "model": "disjoint", "arm_features": {"a": [1.0], "b": [2.0]}}
    assert_error(client.post("/policies/d/evaluations", json={"candidates": [wrong]}), 422)
    assert client.get("/policies/d/evaluations").json() == []
