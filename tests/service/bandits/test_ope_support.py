"""Off-policy estimates on a log that cannot support them: the default (ucb) policy's own log,
evaluated by ``caldec ope`` and ``POST /policies/{name}/evaluations``."""

from __future__ import annotations

import json
from pathlib import Path

from fastapi.testclient import TestClient

from tests.service.bandits.test_api import create
from tests.service.bandits.test_logs import _cli, _play, _wait


def test_a_deterministic_policys_log_gives_untrusted_estimates_by_cli_and_api(
    client: TestClient, cli_env: str, tmp_path: Path
) -> None:
    """The default exploration (ucb) logs propensity 1: another policy cannot be evaluated on
    that log, and both ways in say so instead of showing confident intervals."""
    create(client, algorithm="linucb")
    _play(client, 120)
    out = tmp_path / "ope"
    uniform = json.dumps([{"name": "uniform", "algorithm": "uniform"}])
    result = _cli("ope", "--policy", "p", "--candidates", uniform, "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "not trusted" in result.output and "| uniform | SNIPS |" in result.output
    report = json.loads((out / "results.json").read_text())
    diag = report["candidates"][0]["diagnostics"]
    # (only the first rounds, tied at the prior, were chosen among several arms)
    assert diag["deterministic_share"] > 0.95 and diag["unsupported_mass"] > 0.6
    body = {"candidates": json.loads(uniform), "bootstrap_resamples": 50}
    job = client.post("/policies/p/evaluations", json=body).json()
    done = _wait(client, job)["result"]["candidates"][0]
    assert not done["diagnostics"]["trusted"]
    assert not any(est["trusted"] for est in done["estimates"].values())
