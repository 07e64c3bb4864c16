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

from cli.main import app
from models.ope.logs import read_dsjson, read_obp
from tests.service.bandits.test_api import assert_error, create, row_counts

THETA = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, -0.2], [0.3, 0.3, 0.3, 0.0]])


def _play(client: TestClient, n: int, policy: str = "p", seed: int = 0) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        x = rng.normal(size=4).round(4)
        answer = client.post(
            "/choose-arm",
            json={"policy": policy, "context": x.tolist(), "event_id": f"{policy}-{t}"},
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


@pytest.fixture
def cli_env(migrated_url: str, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("CALDEC_DATABASE_URL", migrated_url)
    return migrated_url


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


def test_caldec_import_warm_starts_a_policy_with_the_logs_propensities(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
    _play(client, 100)
    log = tmp_path / "log.jsonl"
    assert _cli("export", "--policy", "p", "--out", str(log)).exit_code == 0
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
    # the same file again is refused (its event ids are taken) and writes nothing
    again = _cli("import", "--log", str(log), "--policy", "warm", "--event-prefix", "imp-")
    assert again.exit_code != 0 and "already used" in again.output
    assert row_counts(cli_env) == after
    exported = tmp_path / "warm.jsonl"
    assert _cli("export", "--policy", "warm", "--out", str(exported)).exit_code == 0
    assert np.allclose(read_dsjson(exported).pscores, read_dsjson(log).pscores)
