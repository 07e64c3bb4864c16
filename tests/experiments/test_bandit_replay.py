"""The HTTP replay against a real uvicorn process makes the in-process run's decisions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app as cli
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("policy", ["linucb-a1", "callinucb-iso", "callinucb-iso-preq"])
def test_sequential_replay_matches_the_in_process_run(
    migrated_url: str, tmp_path: Path, policy: str
) -> None:
    port = _free_port()
    out = tmp_path / "replay.json"
    args = [
        "replay",
        "bandit",
        "--dataset",
        "synthetic",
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
        assert replay["server"]["counts"]["rewards"] == 1500
        if policy.startswith("callinucb"):
            assert replay["server"]["model_version"] > 1  # refits happened on the server
            assert replay["in_process"]["n_refits"] == replay["server"]["model_version"] - 1
        again = CliRunner().invoke(cli, args)  # the policy name is taken now
        assert again.exit_code == 1 and "already exists" in again.output
