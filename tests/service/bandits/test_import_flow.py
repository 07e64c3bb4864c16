"""``caldec import`` of valid files (issue 26, items 4 and 7): the policy learns them as the API
would, event ids are per policy, the stage locks nothing and a policy changing under it is
handled, and ``--create`` respects the policy and model-size quotas with the API's message; on
SQLite and PostgreSQL. (The refusals: ``test_import_rules.py``.)"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from caldec.models.bandits.policy import PolicyConfig
from caldec.models.ope.logs import open_log
from caldec.service.app import create_app
from caldec.service.bandits import blobs, repository
from caldec.service.bandits.import_stage import forecast_row
from caldec.service.bandits.importer import import_log
from caldec.service.bandits.jobs import sync_from_database
from caldec.service.bandits.tables import ModelVersionRow
from caldec.service.core.db import make_engine, make_session_factory
from caldec.service.core.errors import InvalidInput
from tests.service.bandits.test_api import create, row_counts
from tests.service.bandits.test_import_rules import (
    N,
    _cli,
    _import,
    assert_refused,
    dsjson_lines,
    obp_arrays,
    write_dsjson,
)
from tests.service.conftest import make_settings

# -- valid imports ---------------------------------------------------------------------------


def _scores(client: TestClient, policy: str, x: list[float], event: str) -> list[float]:
    answer = client.post("/choose-arm", json={"policy": policy, "context": x, "event_id": event})
    assert answer.status_code == 200, answer.text
    return [s["mean"] for s in answer.json()["scores"]]


def test_a_valid_dsjson_import_is_learned_as_the_api_would(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    policy = create(client, algorithm="linucb")
    lines = dsjson_lines(200, seed=1)
    before = row_counts(cli_env)
    result = _import(write_dsjson(tmp_path / "log.jsonl", lines), "dsjson")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["rounds"] == 200 and out["model_version"] == 2 and out["write_seconds"] >= 0
    after = row_counts(cli_env)
    assert after["decisions"] - before["decisions"] == 200
    assert after["rewards"] - before["rewards"] == 200
    state = client.app.state  # type: ignore[attr-defined]
    sync_from_database(state.session_factory, state.registry)
    # the policy's model is the batch of the file's rounds learned in order
    model = PolicyConfig.from_stored("linucb", policy["params"]).new_model(3, 4)
    for line in lines:
        x = [line["c"]["x"][f"f{j}"] for j in range(4)]
        model.update(line["_label_Action"] - 1, x, -line["_label_cost"])
    x = [0.3, -0.1, 0.2, 0.0]
    expected, _ = model.predict(np.array(x))
    assert _scores(client, "p", x, "probe") == pytest.approx(expected.tolist(), rel=1e-9)
    assert client.get("/policies/p").json()["counts"]["rewards"] == 200
    exported = client.get("/policies/p/log", params={"format": "dsjson"})
    assert exported.status_code == 200 and len(exported.text.splitlines()) == 200


def test_an_imported_round_reads_back_and_its_id_is_no_retry(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, algorithm="linucb")
    lines = dsjson_lines(20, seed=2)
    assert _import(write_dsjson(tmp_path / "log.jsonl", lines), "dsjson").exit_code == 0
    first = lines[0]
    event = client.get(f"/events/{first['EventId']}")
    assert event.status_code == 200, event.text
    view = event.json()
    assert view["arm"] == "abc"[first["_label_Action"] - 1]
    assert view["reward"]["source"] == "import"
    # the logged arm's score carries the probability the other system logged for it
    assert view["scores"][0]["probability"] == pytest.approx(first["_label_probability"])
    # not an answer of this service: the same id and context decide nothing, 409
    before = row_counts(cli_env)
    x = [first["c"]["x"][f"f{j}"] for j in range(4)]
    again = client.post("/choose-arm", json={"policy": "p", "context": x, "event_id": "ev-0"})
    assert again.status_code == 409, again.text
    assert set(again.json()) == {"type", "detail"} and "imported" in again.json()["detail"]
    assert row_counts(cli_env) == before


def test_an_npz_with_unlogged_distributions_and_eligible_sets_imports_and_evaluates(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, algorithm="linucb")
    arrays: dict[str, Any] = obp_arrays(60)
    arrays["action_dist"][5] = np.nan  # caldec's export of a decision without probabilities
    eligible = [[a, (a + 1) % 3] for a in arrays["action"]]
    arrays["eligible"] = np.array(eligible)
    dist = np.zeros((60, 3))
    for i, listed in enumerate(eligible):
        dist[i, listed] = [0.75, 0.25]
    dist[5] = np.nan
    arrays["action_dist"], arrays["pscore"] = dist, np.where(np.arange(60) == 5, np.nan, 0.75)
    path = tmp_path / "log.npz"
    np.savez(path, **arrays)
    result = _import(path, "obp")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["skipped_without_propensity"] == 1
    obp = client.get("/policies/p/log", params={"format": "obp"})
    assert obp.status_code == 200, obp.text
    records = [json.loads(line) for line in obp.text.splitlines()]
    assert records[0]["eligible"] == sorted(eligible[0])
    assert records[5]["action_dist"] is None and records[0]["action_dist"][eligible[0][0]] == 0.75
    candidates = json.dumps([{"name": "greedy", "algorithm": "linucb", "alpha": 0.0}])
    out = tmp_path / "ope"
    ope = _cli("ope", "--policy", "p", "--candidates", candidates, "--out", str(out),
               "--resamples", "20")  # fmt: skip
    assert ope.exit_code == 0, ope.output


def test_event_ids_are_per_policy_and_a_taken_one_is_refused(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, algorithm="linucb")
    create(client, "q", algorithm="linucb")
    path = write_dsjson(tmp_path / "log.jsonl", dsjson_lines())
    assert _import(path, "dsjson").exit_code == 0
    other = _cli("import", "--log", str(path), "--policy", "q")  # the same ids, another policy
    assert other.exit_code == 0, other.output
    before = row_counts(cli_env)
    assert_refused(_import(path, "dsjson"), "log.jsonl line 1", "'ev-0' was already used by")
    assert row_counts(cli_env) == before


# -- streaming, locking and the policy changing under the import ---------------------------


def test_a_reward_logged_while_the_import_stages_is_learned_by_its_version(
    client: TestClient, migrated_url: str
) -> None:
    """The stage holds no lock (the API writes in the middle of it, on SQLite and PostgreSQL),
    and the import's version is the whole log learned: a restart serves the same model as a
    replay of every logged reward from the initial version."""
    create(client, algorithm="linucb")
    log = open_log_memory(dsjson_lines(300, seed=2))
    factory = make_session_factory(make_engine(migrated_url))
    calls: list[int] = []

    def midway(staged: int) -> None:
        calls.append(staged)
        if len(calls) == 2:  # the API decides and learns a reward for this policy meanwhile
            event = client.post("/choose-arm", json={"policy": "p", "context": [1, 0, 0, 0]})
            assert event.status_code == 200, event.text
            reward = {"event_id": event.json()["event_id"], "reward": 0.7}
            assert client.post("/webhooks/reward", json=reward).status_code == 200

    result = import_log(factory, log, "p", chunk_rounds=50, progress=midway)
    assert calls == [50, 100, 150, 200, 250, 300] and result.rounds == 300
    x = [0.2, 0.1, -0.3, 0.4]
    with TestClient(create_app(make_settings(migrated_url))) as restarted:
        served = _scores(restarted, "p", x, "probe")
    with factory() as session:
        policy = repository.policy_by_name(session, "p")
        assert policy is not None
        first = session.scalars(
            select(ModelVersionRow).where(
                ModelVersionRow.policy_id == policy.id, ModelVersionRow.version == 1
            )
        ).one()
        model = blobs.model_from_version(policy, first)
        rewards = repository.rewards_after(session, policy.id, 0)
        for row in rewards:
            model.update(row.arm_index, np.asarray(row.context), row.reward)
    assert len(rewards) == 301
    assert served == pytest.approx(model.predict(np.array(x))[0].tolist(), rel=1e-9)


def test_an_arm_change_while_the_import_stages_stages_it_again(
    client: TestClient, migrated_url: str
) -> None:
    create(client, algorithm="linucb")
    factory = make_session_factory(make_engine(migrated_url))
    before: dict[str, int] = {}

    def add_arm(staged: int) -> None:
        if not before:
            before.update(row_counts(migrated_url))
            added = client.post("/policies/p/arms", json={"arm": "d"})
            assert added.status_code == 201, added.text

    with pytest.raises(InvalidInput, match="policy 'p' has 4 arms"):
        import_log(factory, open_log_memory(dsjson_lines(120)), "p", chunk_rounds=40,
                   progress=add_arm)  # fmt: skip
    after = row_counts(migrated_url)
    assert after["decisions"] == before["decisions"] and after["rewards"] == before["rewards"]


def open_log_memory(lines: list[dict[str, Any]]) -> Any:
    """A dsjson stream of ``lines`` (through a file: the reader the CLI uses)."""
    import tempfile

    folder = Path(tempfile.mkdtemp())
    return open_log(write_dsjson(folder / "log.jsonl", lines), "dsjson")


# -- quotas ----------------------------------------------------------------------------------


def _api_quota_detail(url: str, body: dict[str, Any], **settings: Any) -> str:
    with TestClient(create_app(make_settings(url, **settings))) as limited:
        response = limited.post("/policies", json=body)
    assert response.status_code == 409 and response.json()["type"] == "quota_exceeded"
    return str(response.json()["detail"])


def test_create_respects_the_policy_quota_with_the_apis_message(
    client: TestClient, cli_env: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    create(client, algorithm="linucb")
    path = write_dsjson(tmp_path / "log.jsonl", dsjson_lines())
    body = {"name": "warm", "algorithm": "callinucb", "arms": ["a", "b", "c"], "n_features": 4}
    detail = _api_quota_detail(cli_env, body, max_policies=1)
    monkeypatch.setenv("CALDEC_MAX_POLICIES", "1")
    before = row_counts(cli_env)
    result = _cli("import", "--log", str(path), "--policy", "warm", "--create")
    assert_refused(result, detail)
    assert row_counts(cli_env) == before
    monkeypatch.setenv("CALDEC_MAX_POLICIES", "2")
    assert _cli("import", "--log", str(path), "--policy", "warm", "--create").exit_code == 0


def test_create_respects_the_model_size_quota_with_the_apis_message(
    cli_env: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    arrays: dict[str, Any] = obp_arrays()
    arrays["context"] = np.random.default_rng(0).normal(size=(N, 200)).round(3)
    path = tmp_path / "wide.npz"
    np.savez(path, **arrays)
    body = {"name": "wide", "algorithm": "callinucb", "arms": ["0", "1", "2"], "n_features": 200}
    detail = _api_quota_detail(cli_env, body, max_model_bytes=2**20)
    monkeypatch.setenv("CALDEC_MAX_MODEL_BYTES", str(2**20))
    before = row_counts(cli_env)
    result = _cli("import", "--log", str(path), "--format", "obp", "--policy", "wide", "--create")
    assert_refused(result, detail)
    assert "CALDEC_MAX_MODEL_BYTES" in detail and row_counts(cli_env) == before


# -- the one-row forecast is the model's ------------------------------------------------------


@pytest.mark.parametrize("algorithm", ["linucb", "callinucb"])
@pytest.mark.parametrize("estimate_noise", [False, True])
def test_the_import_forecast_is_the_models_predict_rows(
    algorithm: str, estimate_noise: bool
) -> None:
    model = PolicyConfig(algorithm=algorithm, estimate_noise=estimate_noise).new_model(3, 4)  # type: ignore[arg-type]
    rng = np.random.default_rng(0)
    for _ in range(50):
        arm = int(rng.integers(3))
        model.update(arm, rng.normal(size=4), float(rng.normal()))
    for arm in range(3):
        x = rng.normal(size=4)
        got = forecast_row(model, arm, x)
        mean, std = model.predict_rows([arm], x[None, :])
        assert got["mean"] == pytest.approx(float(mean[0]), rel=1e-12)
        assert got["std"] == pytest.approx(float(std[0]), rel=1e-9)
        if algorithm == "callinucb":
            _, fstd = model.forecast_rows([arm], x[None, :])  # type: ignore[attr-defined]
            assert got["forecast_std"] == pytest.approx(float(fstd[0]), rel=1e-9)
        else:
            assert "forecast_std" not in got
