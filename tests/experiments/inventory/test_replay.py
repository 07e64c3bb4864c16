"""The inventory replay through a real uvicorn process, end to end on a tiny problem."""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from caldec.models.datasets.favorita import Calendar, load_favorita, load_panel
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.demand_model import DemandModelConfig
from caldec.models.inventory.features import n_features
from caldec.models.inventory.forecaster import save, train_forecaster
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow


def _serve_small(monkeypatch: pytest.MonkeyPatch, artifact: Path) -> None:
    """The server to start serves ``artifact`` with a small planner (fast, not exact)."""
    monkeypatch.setenv("CALDEC_INVENTORY_MODEL", str(artifact))
    monkeypatch.setenv("CALDEC_INVENTORY_CANDIDATES", "200")
    monkeypatch.setenv("CALDEC_INVENTORY_SAMPLES", "20")


def test_replay_walks_the_test_period_and_writes_table_2(
    migrated_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "favorita"
    write(SynthConfig(n_items=2, n_stores=1, start="2013-06-01", end="2016-08-31", seed=4), data)
    artifact = save(
        train_forecaster(
            load_favorita(data, n_items=2),
            DemandModelConfig(n_features=n_features(), epochs=2, mc_samples=10),
        ),
        tmp_path / "art",
    )
    _serve_small(monkeypatch, artifact)
    port = _free_port()
    out = tmp_path / "out"
    with server(migrated_url, port, tmp_path / "server.log", scheduler=0.0):
        result = CliRunner().invoke(
            cli,
            [
                "replay",
                "inventory",
                "--data",
                str(data),
                "--url",
                f"http://127.0.0.1:{port}",
                "--items",
                "2",
                "--seeds",
                "1",
                "--planner",
                "calibrated,heuristic,oracle,calibrated-refit",
                "--model",
                str(artifact),
                "--lead-time",
                "2",
                "--issuing",
                "fifo",
                "--refit-every",
                "30",
                "--out",
                str(out),
            ],
            env=dict(os.environ),
        )
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "results.json").read_text())  # one object per run
    assert [r["planner"] for r in rows] == ["calibrated", "heuristic", "oracle", "calibrated-refit"]
    for row in rows:
        m = row["metrics"]
        assert row["days"] == 92 and m["shipped"] > 0
        assert m["reward"] == -(m["wasted"] + m["stockouts"])
        assert row["parameters"]["rules"]["lead_time"] == 2
        assert row["parameters"]["rules"]["issuing"] == "fifo"
    assert len(rows[-1]["parameters"]["refits"]) == 3  # days 30, 60 and 90
    # the forecast's calibration per day ahead on the test range
    calibration = json.loads((out / "calibration.json").read_text())
    assert [c["day_ahead"] for c in calibration] == [0, 1, 2, 3, 4]
    table = (out / "results.md").read_text()
    assert "| Reward |" in table and "Calibrated" in table and "Oracle" in table
    assert "| day ahead |" in table
    assert (out / "orders.png").stat().st_size > 10_000
    assert (out / "reliability.png").stat().st_size > 10_000


def test_a_failed_replay_keeps_its_finished_runs_and_resumes(
    migrated_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "favorita"
    write(SynthConfig(n_items=2, n_stores=1, start="2013-06-01", end="2016-08-31", seed=5), data)
    # a calendar of its own: train to April, test 20 days of May
    calendar = Calendar("2014-01-01", "2016-04-30", "2016-05-01", "2016-05-20")
    artifact = save(
        train_forecaster(
            load_panel(data, n_items=2, calendar=calendar),
            DemandModelConfig(n_features=n_features(), epochs=2, mc_samples=10),
            calendar=calendar,
        ),
        tmp_path / "art",
    )
    _serve_small(monkeypatch, artifact)
    port = _free_port()
    out = tmp_path / "out"

    def replay(planners: str, *extra: str) -> Any:
        args = ["replay", "inventory", "--data", str(data), "--url", f"http://127.0.0.1:{port}"]
        args += ["--items", "2", "--seeds", "1", "--planner", planners, "--out", str(out)]
        args += ["--train-end", "2016-04-30", "--test-start", "2016-05-01"]
        args += ["--test-end", "2016-05-20"]
        return CliRunner().invoke(cli, [*args, *extra], env=dict(os.environ))

    # no server yet: the first request fails, and the failure names the run, item and day
    failed = replay("heuristic")
    assert failed.exit_code == 1
    assert "heuristic seed 0, items" in failed.output and "day 2016-05-01" in failed.output
    with server(migrated_url, port, tmp_path / "server.log", scheduler=0.0):
        first = replay("heuristic", "--resume")  # the failed attempt is retried, new event ids
        assert first.exit_code == 0, first.output
        rows = _runs(out)
        assert [r["parameters"]["event_prefix"] for r in rows] == ["replay-heuristic-s0-a1-"]
        second = replay("heuristic,uncalibrated", "--resume")
        assert second.exit_code == 0, second.output
        assert "heuristic seed 0: kept from" in second.output
    rows = _runs(out)
    assert [(r["planner"], r["seed"]) for r in rows] == [("heuristic", 0), ("uncalibrated", 0)]
    assert all(r["days"] == 20 and r["parameters"]["calendar"] == asdict(calendar) for r in rows)
    table = json.loads((out / "results.json").read_text())
    assert {r["planner"] for r in table} == {"heuristic", "uncalibrated"}
    kept = next(r for r in table if r["planner"] == "heuristic")
    assert kept["metrics"] == rows[0]["metrics"]  # the kept run, not a rerun
    # forgetting --resume does not empty the file of finished runs
    again = replay("heuristic")
    assert again.exit_code == 1 and "pass --resume to keep them" in again.output
    assert len(_runs(out)) == 2


def _runs(out: Path) -> list[dict[str, Any]]:
    lines = (out / "runs.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line and "started" not in json.loads(line)]


def test_a_run_log_cut_short_by_a_crash_keeps_its_complete_lines(tmp_path: Path) -> None:
    from caldec.experiments.inventory.runlog import ReplayError, RunLog

    path = tmp_path / "runs.jsonl"
    row = {"planner": "heuristic", "seed": 0, "items": 2, "parameters": {"shelf_life": 3}}
    path.write_text(json.dumps({"started": ["heuristic", 0]}) + "\n" + json.dumps(row) + "\n")
    with path.open("a") as handle:
        handle.write('{"planner": "calibrated", "seed": 0, "met')  # killed mid-write
    log = RunLog(path, resume=True)
    assert list(log.done) == [("heuristic", 0)] and log.attempts == {("heuristic", 0): 1}
    assert path.read_text().endswith("\n")  # the next append starts on a line of its own
    log.start("calibrated", 0)
    assert [json.loads(line) for line in path.read_text().splitlines()][-1] == {
        "started": ["calibrated", 0]
    }
    path.write_text("not json\n" + json.dumps(row) + "\n")  # damage inside: refuse, say where
    with pytest.raises(ReplayError, match="line 1"):
        RunLog(path, resume=True)


def test_arms_that_cannot_run_are_refused_before_anything_runs(tmp_path: Path) -> None:
    from caldec.experiments.inventory.arms import ArmError, check_arms

    with pytest.raises(ArmError, match="unknown planner"):
        check_arms(["calibrated", "clairvoyant"], tmp_path, None)
    with pytest.raises(ArmError, match="synth.json"):
        check_arms(["oracle"], tmp_path, None)
    with pytest.raises(ArmError, match="needs --model"):
        check_arms(["calibrated-refit"], tmp_path, None)
    model = tmp_path / "demand-v1.npz"
    model.with_suffix(".json").write_text(json.dumps({"metrics": {"by": "store"}}))
    with pytest.raises(ArmError, match="per store"):
        check_arms(["calibrated"], tmp_path, model)


def test_resume_of_a_replay_never_started_starts_it(tmp_path: Path) -> None:
    from caldec.experiments.inventory.runlog import RunLog

    log = RunLog(tmp_path / "new" / "out" / "runs.jsonl", resume=True)
    assert log.start("heuristic", 0) == 0  # the folder is made, the attempt marked
    assert (tmp_path / "new" / "out" / "runs.jsonl").read_text().count("started") == 1


def test_replay_of_a_count_model_sends_what_is_known_ahead(
    migrated_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A count-gbm model through a real server: the replay sends each item's promotions, the
    server plans on negative binomial scenarios, and the report scores their randomized PIT."""
    from caldec.models.datasets.known_ahead import load_known_ahead
    from caldec.models.inventory import count_artifact
    from caldec.models.inventory.count_forecaster import CountModelConfig, train_count_forecaster

    data = tmp_path / "favorita"
    write(SynthConfig(n_items=2, n_stores=2, start="2013-06-01", end="2016-08-31", seed=4), data)
    calendar = Calendar(test_end="2016-06-30")
    panel = load_panel(data, n_items=2, calendar=calendar)
    model = train_count_forecaster(
        panel, load_known_ahead(data, panel), CountModelConfig(n_trees=40), calendar
    )
    artifact = count_artifact.save(model, tmp_path / "art")
    _serve_small(monkeypatch, artifact)
    port = _free_port()
    out = tmp_path / "out"
    args = ["replay", "inventory", "--data", str(data), "--url", f"http://127.0.0.1:{port}",
            "--items", "2", "--seeds", "1", "--planner", "calibrated,uncalibrated",
            "--model", str(artifact), "--test-end", "2016-06-30", "--out", str(out)]  # fmt: skip
    with server(migrated_url, port, tmp_path / "server.log", scheduler=0.0):
        result = CliRunner().invoke(cli, args, env=dict(os.environ))
        refused = CliRunner().invoke(
            cli, [*args[:-2], "--planner", "calibrated-refit", "--out", str(tmp_path / "o2")]
        )
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "results.json").read_text())
    assert [r["planner"] for r in rows] == ["calibrated", "uncalibrated"]
    assert all(r["days"] == 30 and r["metrics"]["shipped"] > 0 for r in rows)
    logged = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    traces = [r["trace"] for r in logged if "trace" in r]
    assert len(traces[0]["size"]) == 30  # negative binomial sizes came back
    calibration = json.loads((out / "calibration.json").read_text())
    assert [c["n"] for c in calibration] == [60, 58, 56, 54, 52]  # 2 items, 30 days, in range
    assert all(c["raw"] < 0.3 for c in calibration)  # 60 points: eq. 2's noise alone is ~0.05
    assert refused.exit_code == 2 and "caldec inventory compare" in refused.output
