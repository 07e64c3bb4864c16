"""Refits through the HTTP API: a miscalibrated stream is recalibrated on held-out logged
rewards, and the new version is served."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from caldec.models.calibration.split import in_evaluation_part
from tests.service.bandits.test_api import ARMS, D, assert_error, choose, create


def _send(client: TestClient, events: list[dict[str, object]]) -> None:
    """The rewards in batches of 200."""
    for start in range(0, len(events), 200):
        response = client.post("/webhooks/reward", json={"events": events[start : start + 200]})
        assert response.status_code == 200, response.text


def _miscalibrated_stream(client: TestClient, policy: str, n: int, seed: int = 0) -> None:
    """Rewards with noise 0.5: a policy without ``estimate_noise`` forecasts unit noise."""
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(len(ARMS), D))
    events = []
    for i in range(n):
        x = rng.normal(size=D)
        event_id = f"{policy}-{i}" if seed == 0 else f"{policy}-{seed}-{i}"
        out = choose(client, policy, [float(v) for v in x], event_id=event_id)
        arm = ARMS.index(out["arm"])
        events.append(
            {"event_id": out["event_id"], "reward": float(x @ theta[arm] + 0.5 * rng.normal())}
        )
    _send(client, events)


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


def _stream_a_candidate_loses_on(client: TestClient, policy: str, n: int) -> None:
    """Rewards that make a refit's candidate worse than the identity it would replace, by
    construction: the events of the recalibrator's fit part (the policy's split, seed 0 and
    the default evaluation fraction 0.25) are nearly noiseless, so the candidate narrows
    every forecast; those it is measured on have unit noise, which the unrecalibrated
    forecast (unit noise, ``estimate_noise`` off) describes."""
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(len(ARMS), D))
    events = []
    for i in range(n):
        x = rng.normal(size=D)
        out = choose(client, policy, [float(v) for v in x], event_id=f"{policy}-{i}")
        noise = 1.0 if in_evaluation_part("0", out["event_id"], 0.25) else 0.01
        reward = float(x @ theta[ARMS.index(out["arm"])] + noise * rng.normal())
        events.append({"event_id": out["event_id"], "reward": reward})
    _send(client, events)


def test_every_refit_attempt_accepted_or_rejected_is_stored_and_listed_newest_first(
    client: TestClient,
) -> None:
    create(client, "tried", estimate_noise=False, refit_every_n=10**6)
    assert client.get("/policies/tried/refits").json() == []
    _miscalibrated_stream(client, "tried", 400)
    first = client.post("/policies/tried/refit").json()
    assert first["accepted"] and first["model_version"] == 2
    assert first["detail"].startswith("accepted (held-out calibration error ")
    assert first["detail"].endswith("stored and serving as version 2")
    create(client, "kept", estimate_noise=False, refit_every_n=10**6)
    _stream_a_candidate_loses_on(client, "kept", 400)
    second = client.post("/policies/kept/refit").json()
    assert not second["accepted"] and second["model_version"] == 1, second
    assert second["detail"].startswith("rejected (held-out calibration error ")
    assert second["detail"].endswith("version 1 keeps serving")
    (kept,) = client.get("/policies/kept/refits").json()
    assert not kept["accepted"] and kept["model_version"] == 1
    assert kept["calibration_error_before"] == second["metrics"]["calibration_error_serving"]
    assert kept["calibration_error_candidate"] == second["metrics"]["calibration_error_candidate"]
    assert [v["reason"] for v in client.get("/policies/kept/versions").json()] == ["initial"]
    _miscalibrated_stream(client, "tried", 200, seed=3)
    again = client.post("/policies/tried/refit").json()
    listed = client.get("/policies/tried/refits").json()
    assert [a["accepted"] for a in listed] == [again["accepted"], True]
    assert listed[0]["id"] > listed[1]["id"] and listed[1]["model_version"] == 2
    assert listed[1]["metrics"] == first["metrics"]
    assert listed[0]["log_position"] > listed[1]["log_position"]
    page = client.get("/policies/tried/refits?limit=1")
    assert [a["id"] for a in page.json()] == [listed[0]["id"]]
    after = page.headers["x-next-cursor"]
    assert [a["id"] for a in client.get(f"/policies/tried/refits?after={after}").json()] == [
        listed[1]["id"]
    ]
    assert_error(client.get("/policies/nobody/refits"), 404, "not_found")
