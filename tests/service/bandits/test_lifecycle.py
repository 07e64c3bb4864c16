"""Restarts, background refits, and versions made by another process."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from caldec.cli.serve import app as cli
from caldec.service.app import create_app
from caldec.service.bandits.jobs import sync_from_database
from tests.service.bandits.test_api import ARMS, D, choose, create
from tests.service.conftest import make_settings


def _feed(client: TestClient, policy: str, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(len(ARMS), D))
    for i in range(n):
        x = rng.normal(size=D)
        out = choose(client, policy, [float(v) for v in x], event_id=f"{policy}-{seed}-{i}")
        reward = float(x @ theta[ARMS.index(out["arm"])] + 0.5 * rng.normal())
        response = client.post(
            "/webhooks/reward", json={"event_id": out["event_id"], "reward": reward}
        )
        assert response.status_code == 200


def _probe(client: TestClient, policy: str) -> list[dict[str, float]]:
    return choose(client, policy, [0.3, -0.2, 0.5, 1.0])["scores"]


def test_a_restarted_app_serves_the_same_state(migrated_url: str) -> None:
    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as client:
        create(client, "cal", refit_every_n=10**6)
        create(client, "lin", algorithm="linucb")
        _feed(client, "cal", 200)
        _feed(client, "lin", 100, seed=1)
        assert client.post("/policies/cal/refit").status_code == 200
        _feed(client, "cal", 50, seed=2)  # rewards after the refit's log position
        before = {p: _probe(client, p) for p in ("cal", "lin")}
        counts = client.get("/policies/cal").json()["counts"]
    with TestClient(create_app(settings)) as client:
        assert {p: _probe(client, p) for p in ("cal", "lin")} == before
        assert client.get("/policies/cal").json()["counts"]["decisions"] == counts["decisions"] + 1
        assert client.get("/policies/cal").json()["model_version"] == 2


def test_the_background_scheduler_refits_after_n_calibration_rewards(migrated_url: str) -> None:
    settings = make_settings(migrated_url, scheduler_interval_seconds=0.05)
    with TestClient(create_app(settings)) as client:
        # unit noise assumed, 0.5 observed: every candidate recalibrator is accepted
        create(client, "cal", refit_every_n=40, estimate_noise=False)
        _feed(client, "cal", 200)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if client.get("/policies/cal").json()["model_version"] > 1:
                break
            time.sleep(0.05)
        versions = client.get("/policies/cal/versions").json()
        assert len(versions) >= 2 and versions[-1]["reason"] == "refit"
        assert all(v["metrics"]["n_fit"] > 0 for v in versions[1:])


def test_the_scheduler_snapshots_long_replays(migrated_url: str) -> None:
    settings = make_settings(migrated_url, scheduler_interval_seconds=0.05, snapshot_every=30)
    with TestClient(create_app(settings)) as client:
        create(client, "lin", algorithm="linucb")
        _feed(client, "lin", 60)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            versions = client.get("/policies/lin/versions").json()
            if any(v["reason"] == "snapshot" for v in versions):
                break
            time.sleep(0.05)
        assert any(v["reason"] == "snapshot" for v in versions)
        before = _probe(client, "lin")
    with TestClient(create_app(settings)) as client:
        assert _probe(client, "lin") == before


def test_cli_refit_makes_a_version_the_server_picks_up(migrated_url: str) -> None:
    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as client:
        create(client, "cal", refit_every_n=10**6)
        _feed(client, "cal", 200)
        runner = CliRunner()
        result = runner.invoke(
            cli, ["refit", "--policy", "cal"], env={"CALDEC_DATABASE_URL": migrated_url}
        )
        assert result.exit_code == 0, result.output
        assert '"model_version": 2' in result.output
        assert client.get("/policies/cal").json()["model_version"] == 1
        app = client.app
        sync_from_database(app.state.session_factory, app.state.registry)  # type: ignore[attr-defined]
        assert client.get("/policies/cal").json()["model_version"] == 2
        assert choose(client, "cal")["model_version"] == 2
        missing = runner.invoke(
            cli, ["refit", "--policy", "nope"], env={"CALDEC_DATABASE_URL": migrated_url}
        )
        assert missing.exit_code == 2


def test_a_failed_refit_is_logged_and_leaves_the_serving_model_as_it_was(
    migrated_url: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from caldec.models.bandits.callinucb import CalLinUCB
    from caldec.service.bandits.jobs import run_due_work

    with TestClient(create_app(make_settings(migrated_url))) as client:
        create(client, "cal", refit_every_n=5, calibration_fraction=0.5)
        _feed(client, "cal", 100)
        before = _probe(client, "cal")

        def broken(self: CalLinUCB, arms: object, pit: object) -> CalLinUCB:
            raise RuntimeError("injected fault in the recalibrator fit")

        monkeypatch.setattr(CalLinUCB, "fit_recalibration", broken)
        state = client.app.state  # type: ignore[attr-defined]
        with caplog.at_level("ERROR", logger="caldec.bandits.jobs"):
            run_due_work(state.session_factory, state.registry, 10**9, state.coordination)
        assert "serving model unchanged" in caplog.text
        assert "injected fault" in caplog.text
        assert _probe(client, "cal") == before
        assert client.get("/policies/cal").json()["model_version"] == 1
        assert [v["reason"] for v in client.get("/policies/cal/versions").json()] == ["initial"]


def test_versions_page_newest_first_and_names_of_dots_alone_are_refused(
    client: TestClient,
) -> None:
    create(client, "v")
    for _ in range(4):  # versions 2..5
        assert client.post("/policies/v/reset").status_code == 200
    oldest = client.get("/policies/v/versions?limit=2")
    assert [v["version"] for v in oldest.json()] == [1, 2]
    first = client.get("/policies/v/versions?order=desc&limit=2")
    assert [v["version"] for v in first.json()] == [5, 4]
    cursor = first.headers["X-Next-Cursor"]
    assert f"after={cursor}" in first.headers["Link"] and "order=desc" in first.headers["Link"]
    second = client.get(f"/policies/v/versions?order=desc&limit=2&after={cursor}")
    assert [v["version"] for v in second.json()] == [3, 2]
    last = client.get(
        f"/policies/v/versions?order=desc&limit=2&after={second.headers['X-Next-Cursor']}"
    )
    assert [v["version"] for v in last.json()] == [1] and "X-Next-Cursor" not in last.headers
    # "." and ".." are path segments a browser rewrites: such a policy could not be addressed
    for name in (".", "..", "..."):
        body = {"name": name, "algorithm": "linucb", "arms": ["a"], "n_features": 2}
        assert client.post("/policies", json=body).status_code == 422
    assert client.post("/policies", json={**body, "name": ".x."}).status_code == 201
