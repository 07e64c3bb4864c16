"""A policy's log out (dsjson that Vowpal Wabbit reads, OBP arrays), back in (import), and
evaluated off-policy (caldec ope), against real databases."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from caldec.cli.main import app
from caldec.models.ope.logs import read_dsjson, read_obp
from tests.service.bandits.test_api import assert_error, create, row_counts

THETA = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, -0.2], [0.3, 0.3, 0.3, 0.0]])


def _play(
    client: TestClient, n: int, policy: str = "p", seed: int = 0, prefix: str = ""
) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        x = rng.normal(size=4).round(4)
        answer = client.post(
            "/choose-arm",
            json={"policy": policy, "context": x.tolist(), "event_id": f"{prefix}{policy}-{t}"},
        ).json()
        arm = ["a", "b", "c"].index(answer["arm"])
        reward = float(THETA[arm] @ x + rng.normal(scale=0.1))
        client.post("/webhooks/reward", json={"event_id": answer["event_id"], "reward": reward})
        out.append({**answer, "reward": reward, "x": x})
    return out


def _lines(client: TestClient, fmt: str, **query: str) -> list[dict[str, Any]]:
    response = client.get("/policies/p/log", params={"format": fmt, **query})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("application/x-ndjson")
    return [json.loads(line) for line in response.text.splitlines()]


def test_the_dsjson_export_holds_every_rewarded_round_and_vw_reads_it(
    client: TestClient, tmp_path: Path
) -> None:
    from vowpalwabbit import pyvw

    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    played = _play(client, 60)
    client.post("/choose-arm", json={"policy": "p", "context": [0, 0, 0, 0], "event_id": "open"})
    lines = _lines(client, "dsjson")
    assert [line["EventId"] for line in lines] == [p["event_id"] for p in played]  # not "open"
    for line, p in zip(lines, played, strict=True):
        assert line["_label_cost"] == pytest.approx(-p["reward"])
        assert line["_label_probability"] == pytest.approx(p["probability"])
        assert line["_label_Action"] == ["a", "b", "c"].index(p["arm"]) + 1 == line["a"][0]
        assert sum(line["p"]) == pytest.approx(1.0) and line["p"][0] == line["_label_probability"]
    path = tmp_path / "log.json"
    path.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    vw = pyvw.Workspace(f"--cb_explore_adf --dsjson -d {path} --quiet")
    vw.run_parser()
    assert vw.get_weighted_examples() == 60  # every line parsed as one labelled example
    vw.finish()
    back = read_dsjson(path)
    assert back.n == 60 and np.allclose(back.contexts, [p["x"] for p in played])
    assert np.allclose(back.pscores, [p["probability"] for p in played])


def test_the_obp_export_and_the_time_range(client: TestClient) -> None:
    create(client, exploration="softmax", temperature=0.5)
    played = _play(client, 20)
    records = _lines(client, "obp")
    assert [r["action"] for r in records] == [["a", "b", "c"].index(p["arm"]) for p in played]
    assert all(r["position"] == 0 and len(r["action_dist"]) == 3 for r in records)
    assert _lines(client, "obp", **{"from": "2999-01-01T00:00:00"}) == []
    assert len(_lines(client, "obp", to="2999-01-01T00:00:00Z")) == 20


@pytest.mark.parametrize(
    "query",
    [{"format": "csv"}, {"from": "yesterday"}, {"from": "2030-01-02", "to": "2030-01-01"}],
)
def test_a_bad_export_request_is_a_clear_422(client: TestClient, query: dict[str, str]) -> None:
    create(client)
    assert_error(client.get("/policies/p/log", params=query), 422)


def test_an_unknown_policy_has_no_log(client: TestClient) -> None:
    assert_error(client.get("/policies/nope/log"), 404, "not_found")
    assert_error(client.get("/policies/bad%00name/log"), 404, "not_found")


def _cli(*args: str) -> Any:
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def test_caldec_export_writes_files_that_read_back_the_same(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, exploration="thompson", thompson_draws=200)
    played = _play(client, 40)
    for name in ("log.npz", "log.parquet", "log.jsonl"):
        fmt = "obp"
        result = _cli("export", "--policy", "p", "--format", fmt, "--out", str(tmp_path / name))
        assert result.exit_code == 0, result.output
        assert json.loads(result.output)["rounds"] == 40
        back = read_obp(tmp_path / name)
        assert back.n == 40
        assert np.allclose(back.rewards, [p["reward"] for p in played])
        assert np.allclose(back.pscores, [p["probability"] for p in played])
        assert np.allclose(back.contexts, [p["x"] for p in played])
    result = _cli(
        "export", "--policy", "p", "--format", "dsjson", "--out", str(tmp_path / "d.jsonl")
    )
    assert result.exit_code == 0 and read_dsjson(tmp_path / "d.jsonl").n == 40


@pytest.mark.parametrize(
    "args",
    [
        ["--policy", "nope", "--format", "dsjson"],
        ["--policy", "p", "--format", "csv"],
        ["--policy", "p", "--format", "dsjson", "--from", "soon"],
    ],
)
def test_caldec_export_refuses_bad_input_in_one_line(
    client: TestClient, cli_env: str, tmp_path: Path, args: list[str]
) -> None:
    create(client)
    result = _cli("export", *args, "--out", str(tmp_path / "x.jsonl"))
    assert result.exit_code != 0 and "error:" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "x.jsonl").exists()


CANDIDATES = json.dumps(
    [
        {"name": "same", "algorithm": "linucb", "exploration": "epsilon", "epsilon": 0.3},
        {"name": "greedy", "algorithm": "linucb", "alpha": 0.0},
        {"name": "uniform", "algorithm": "uniform"},
    ]
)


def test_caldec_ope_on_a_policys_log_writes_the_report(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    played = _play(client, 300)
    out = tmp_path / "ope"
    result = _cli(
        "ope", "--policy", "p", "--candidates", CANDIDATES, "--out", str(out), "--resamples", "100"
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "results.json").read_text())
    assert report["n_rounds"] == 300 and (out / "ope.png").stat().st_size > 0
    assert "| same | SNIPS |" in (out / "results.md").read_text()
    same = report["candidates"][0]["estimates"]
    logged = float(np.mean([p["reward"] for p in played]))
    # the logging policy evaluated on its own log: every weight is 1, IPS is the logged mean
    assert same["ips"]["value"] == pytest.approx(logged) and same["ips"]["ess"] == 300
    uniform = report["candidates"][2]["estimates"]["ips"]
    assert uniform["low"] < uniform["value"] < uniform["high"]


def test_caldec_ope_refuses_a_log_without_propensities(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    rows = [{"action": i % 2, "reward": 1.0, "context": [1.0], "pscore": None} for i in range(10)]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    result = _cli(
        "ope",
        "--log",
        str(path),
        "--format",
        "obp",
        "--candidates",
        CANDIDATES,
        "--out",
        str(tmp_path / "o"),
    )
    assert result.exit_code == 2 and "has a logged propensity" in result.output
    assert not (tmp_path / "o").exists()
    for fmt in ("csv", "dsjson"):
        result = _cli("ope", "--log", str(path), "--format", fmt, "--candidates", CANDIDATES)
        assert result.exit_code == 2 and "Traceback" not in result.output


def _epsilon_log(client: TestClient, n: int, path: Path) -> Path:
    """An epsilon-greedy LinUCB policy ``p`` played ``n`` rounds, its log exported to ``path``."""
    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    _play(client, n)
    assert _cli("export", "--policy", "p", "--out", str(path)).exit_code == 0
    return path


def test_caldec_import_warm_starts_a_policy_with_the_logs_propensities(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    log = _epsilon_log(client, 100, tmp_path / "log.jsonl")
    before = row_counts(cli_env)
    result = _cli(
        "import",
        "--log",
        str(log),
        "--policy",
        "warm",
        "--create",
        "--algorithm",
        "callinucb",
        "--event-prefix",
        "imp-",
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["rounds"] == 100
    after = row_counts(cli_env)
    assert (
        after["decisions"] - before["decisions"] == 100
        and after["rewards"] - before["rewards"] == 100
    )
    warm = client.get("/policies/warm").json()
    assert warm["counts"]["rewards"] == 100 and warm["arms"] == ["a", "b", "c"]
    # the imported rounds carry the forecasts a refit calibrates on
    refit = client.post("/policies/warm/refit")
    assert refit.status_code == 200, refit.text
    assert refit.json()["metrics"]["n_fit"] + refit.json()["metrics"]["n_eval"] == 100
    after = row_counts(cli_env)
    # the same file again is refused (its event ids are taken) and writes nothing
    again = _cli("import", "--log", str(log), "--policy", "warm", "--event-prefix", "imp-")
    assert again.exit_code != 0 and "already used" in again.output
    assert row_counts(cli_env) == after
    exported = tmp_path / "warm.jsonl"
    assert _cli("export", "--policy", "warm", "--out", str(exported)).exit_code == 0
    assert np.allclose(read_dsjson(exported).pscores, read_dsjson(log).pscores)


def _wait(client: TestClient, job: dict[str, Any], seconds: float = 60.0) -> dict[str, Any]:
    import time

    deadline = time.monotonic() + seconds
    got: dict[str, Any] = {}
    while time.monotonic() < deadline:
        got = client.get(f"/policies/p/evaluations/{job['id']}").json()
        if got["status"] in ("done", "failed"):
            return got
        time.sleep(0.1)
    raise AssertionError(f"evaluation {job['id']} did not finish: {got}")


def test_an_evaluation_job_runs_candidates_on_the_policys_own_log(client: TestClient) -> None:
    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    played = _play(client, 200)
    body = {"candidates": json.loads(CANDIDATES), "bootstrap_resamples": 50}
    response = client.post("/policies/p/evaluations", json=body)
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["status"] in ("queued", "running", "done")
    _play(client, 10, seed=9, prefix="later-")  # rounds after the job was posted are not part of it
    done = _wait(client, job)
    assert done["status"] == "done", done
    result = done["result"]
    assert result["n_rounds"] == 200
    assert result["logged_value"] == pytest.approx(np.mean([p["reward"] for p in played]))
    names = [c["name"] for c in result["candidates"]]
    assert names == ["same", "greedy", "uniform"]
    assert set(result["candidates"][0]["estimates"]) == {"dm", "ips", "snips", "dr"}
    assert [j["id"] for j in client.get("/policies/p/evaluations").json()] == [job["id"]]


def test_an_evaluation_of_a_log_without_rounds_fails_with_its_reason(client: TestClient) -> None:
    create(client)
    job = client.post("/policies/p/evaluations", json={"candidates": json.loads(CANDIDATES)}).json()
    failed = _wait(client, job)
    assert failed["status"] == "failed" and "no rewarded rounds" in failed["error"]


@pytest.mark.parametrize(
    "body",
    [
        {"candidates": []},
        {"candidates": [{"name": "x", "algorithm": "magic"}]},
        {"candidates": [{"name": "x", "algorithm": "linucb", "alpha": 1e308}]},
        {"candidates": [{"name": "x\u0000", "algorithm": "linucb"}]},
        {"candidates": [{"name": "x", "algorithm": "linucb"}], "estimators": ["vw"]},
    ],
)
def test_a_bad_evaluation_request_is_a_422_that_stores_nothing(
    client: TestClient, body: dict[str, Any]
) -> None:
    create(client)
    assert_error(client.post("/policies/p/evaluations", json=body), 422)
    assert client.get("/policies/p/evaluations").json() == []
    assert_error(client.get("/policies/p/evaluations/999"), 404, "not_found")
    good = {"candidates": json.loads(CANDIDATES)}
    assert_error(client.post("/policies/nope/evaluations", json=good), 404)


def test_a_job_whose_process_died_is_run_again_by_the_next_server(migrated_url: str) -> None:
    from datetime import timedelta

    from sqlalchemy import create_engine, update

    from caldec.service.app import create_app
    from caldec.service.bandits.tables import EvaluationRow
    from caldec.service.core.db import utcnow
    from tests.service.conftest import make_settings

    with TestClient(create_app(make_settings(migrated_url))) as first:
        create(first, algorithm="linucb", exploration="epsilon", epsilon=0.3)
        _play(first, 50)
        job = first.post("/policies/p/evaluations", json={"candidates": json.loads(CANDIDATES)})
        job_id = job.json()["id"]
        _wait(first, job.json())
    engine = create_engine(migrated_url)  # as if its process died mid-run, long ago
    with engine.begin() as conn:
        conn.execute(
            update(EvaluationRow)
            .where(EvaluationRow.id == job_id)
            .values(status="running", result=None, heartbeat_at=utcnow() - timedelta(hours=1))
        )
    engine.dispose()
    with TestClient(create_app(make_settings(migrated_url))) as second:
        again = _wait(second, {"id": job_id})
        assert again["status"] == "done" and again["result"]["n_rounds"] == 50


@pytest.mark.parametrize(
    "change",
    [
        {"_label_cost": float("nan")},
        {"_label_cost": -1e308},
        {"c": {"x": {"f0": 1e308, "f1": 0.0, "f2": 0.0, "f3": 0.0}}},
        {"_label_probability": 0.0},
        {"_label_Action": 9},
    ],
)
def test_caldec_import_refuses_a_bad_log_and_writes_nothing(
    client: TestClient, cli_env: str, tmp_path: Path, change: dict[str, Any]
) -> None:
    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    _play(client, 20)
    log = tmp_path / "log.jsonl"
    assert _cli("export", "--policy", "p", "--out", str(log)).exit_code == 0
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    bad = {**lines[7], **change}
    if "c" in change:
        bad["c"]["_multi"] = lines[7]["c"]["_multi"]
    lines[7] = bad
    log.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    before = row_counts(cli_env)
    result = _cli("import", "--log", str(log), "--policy", "p", "--event-prefix", "again-")
    assert result.exit_code != 0 and "error:" in result.output and "Traceback" not in result.output
    assert row_counts(cli_env) == before


def test_an_import_reaches_a_running_server_and_survives_its_restart(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    from caldec.service.app import create_app
    from caldec.service.bandits.jobs import sync_from_database
    from tests.service.conftest import make_settings

    log = _epsilon_log(client, 60, tmp_path / "log.jsonl")
    create(client, "q", algorithm="linucb")
    choose_q = client.post("/choose-arm", json={"policy": "q", "context": [0.1, 0.2, 0.3, 0.4]})
    assert choose_q.status_code == 200
    result = _cli("import", "--log", str(log), "--policy", "q", "--event-prefix", "imp-")
    assert result.exit_code == 0, result.output
    state = client.app.state  # type: ignore[attr-defined]
    sync_from_database(state.session_factory, state.registry)  # the server's periodic sync
    served = client.get("/policies/q").json()
    assert served["model_version"] == json.loads(result.output)["model_version"]
    assert served["counts"]["rewards"] == 60
    _reward = client.post(
        "/webhooks/reward", json={"event_id": choose_q.json()["event_id"], "reward": 0.5}
    )
    assert _reward.status_code == 200
    x = {"policy": "q", "context": [0.3, -0.1, 0.2, 0.0]}
    before = client.post("/choose-arm", json={**x, "event_id": "probe-1"}).json()["scores"]
    with TestClient(create_app(make_settings(cli_env))) as restarted:
        after = restarted.post("/choose-arm", json={**x, "event_id": "probe-2"}).json()["scores"]
    assert [s["mean"] for s in after] == pytest.approx([s["mean"] for s in before], rel=1e-9)
