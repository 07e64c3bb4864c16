"""The HTTP replay against a real uvicorn process makes the in-process run's decisions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(
    ("dataset", "policy", "rounds"),
    [
        ("synthetic", "linucb-a1", 1500),
        ("synthetic", "callinucb-a1", 1500),
        ("synthetic", "callinucb-holdout", 1500),
        ("wine", "callinucb-auto-platt", 178),  # 0/1 rewards: the Bernoulli forecast
    ],
)
def test_sequential_replay_matches_the_in_process_run(
    migrated_url: str, tmp_path: Path, dataset: str, policy: str, rounds: int
) -> None:
    port = _free_port()
    out = tmp_path / "replay.json"
    args = [
        "replay",
        "bandit",
        "--dataset",
        dataset,
        "--policy",
        policy,
        "--url",
        f"http://127.0.0.1:{port}",
        "--horizon",
        "1500",
        "--seed",
        "2",
        "--out",
        str(out),
    ]
    with server(migrated_url, port, tmp_path / "server.log"):
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 0, result.output
        replay = json.loads(out.read_text())
        assert replay["matches_in_process"] is True
        assert replay["metrics"]["cumulative_reward"] == replay["in_process"]["cumulative_reward"]
        assert replay["server"]["counts"]["rewards"] == rounds
        if policy.startswith("callinucb"):
            assert replay["server"]["model_version"] > 1  # refits happened on the server
            assert replay["in_process"]["n_refits"] == replay["server"]["model_version"] - 1
            assert replay["metrics"]["n_refits"] == replay["in_process"]["n_refits"]  # the server's
        again = CliRunner().invoke(cli, args)  # the policy name is taken now
        assert again.exit_code == 1 and "already exists" in again.output


def test_an_exploring_replay_logs_propensities_another_policy_can_be_evaluated_on(
    migrated_url: str, tmp_path: Path
) -> None:
    """--exploration epsilon replays a bench policy exploring (its name says so), still the
    in-process run's decisions, and its log supports any candidate; a bad value is one line."""
    import httpx

    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    args = ["replay", "bandit", "--dataset", "synthetic", "--policy", "linucb-a1", "--url", base]
    args += ["--horizon", "300", "--out", str(tmp_path / "r.json")]
    with server(migrated_url, port, tmp_path / "server.log"):
        refused = CliRunner().invoke(cli, [*args, "--exploration", "epsilon", "--epsilon", "2"])
        assert refused.exit_code == 2 and "epsilon must be <= 1" in refused.output
        result = CliRunner().invoke(cli, [*args, "--exploration", "epsilon", "--epsilon", "0.3"])
        assert result.exit_code == 0, result.output
        replay = json.loads((tmp_path / "r.json").read_text())
        assert replay["matches_in_process"] is True
        name = "synthetic-linucb-a1-epsilon-s0"
        lines = httpx.get(f"{base}/policies/{name}/log", params={"format": "obp"}).text
        rows = [json.loads(line) for line in lines.splitlines() if line.strip()]
        assert len(rows) == 300 and all(0 < r["pscore"] < 1 for r in rows)
        assert all(min(r["action_dist"]) >= 0.3 / len(r["action_dist"]) - 1e-9 for r in rows)
