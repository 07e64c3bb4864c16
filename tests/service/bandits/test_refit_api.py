"""Refits through the HTTP API: a miscalibrated stream is recalibrated on held-out logged
rewards, and the new version is served."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from tests.service.bandits.test_api import ARMS, D, assert_error, choose, create


def _miscalibrated_stream(client: TestClient, policy: str, n: int, seed: int = 0) -> None:
    """Rewards with noise 0.5: a policy without ``estimate_noise`` forecasts unit noise."""
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(len(ARMS), D))
    events = []
    for i in range(n):
        x = rng.normal(size=D)
        out = choose(client, policy, [float(v) for v in x], event_id=f"{policy}-{i}")
        arm = ARMS.index(out["arm"])
        events.append(
            {"event_id": out["event_id"], "reward": float(x @ theta[arm] + 0.5 * rng.normal())}
        )
    for start in range(0, n, 200):
        response = client.post("/webhooks/reward", json={"events": events[start : start + 200]})
        assert response.status_code == 200, response.text


def test_refit_on_held_out_log_lowers_calibration_error_and_swaps_a_new_version(
    client: TestClient,
) -> None:
    create(
        client,
        "cal",
        calibration="holdout",
        calibration_fraction=0.3,
        estimate_noise=False,
        refit_every_n=10**6,
    )
    create(client, "lin", algorithm="linucb")
    assert_error(client.post("/policies/lin/refit"), 409, "refit_unavailable")
    assert_error(client.post("/policies/cal/refit"), 409, "refit_unavailable")  # no data yet
    _miscalibrated_stream(client, "cal", 800)
    result = client.post("/policies/cal/refit")
    assert result.status_code == 200, result.text
    refit = result.json()
    metrics = refit["metrics"]
    assert refit["accepted"] and refit["model_version"] == 2
    assert metrics["n_fit"] + metrics["n_eval"] > 150 and metrics["n_eval"] > 20
    assert metrics["calibration_error_after"] < metrics["calibration_error_before"] / 3
    assert choose(client, "cal")["model_version"] == 2
    described = client.get("/policies/cal").json()
    assert described["recalibrated"] and described["calibration"]["model_version"] == 2
    versions = client.get("/policies/cal/versions").json()
    assert [v["reason"] for v in versions] == ["initial", "refit"]
    assert versions[1]["metrics"]["calibration_error_raw"] == metrics["calibration_error_raw"]


def test_prequential_policies_train_on_every_reward_and_refit_from_logged_scores(
    client: TestClient,
) -> None:
    create(client, "pre", calibration="prequential", estimate_noise=True, refit_every_n=10**6)
    _miscalibrated_stream(client, "pre", 300, seed=1)
    counts = client.get("/policies/pre").json()["counts"]
    assert counts["training_rewards"] == 300 and counts["calibration_rewards"] == 300
    refit = client.post("/policies/pre/refit").json()
    assert refit["metrics"]["n_fit"] + refit["metrics"]["n_eval"] == 300
