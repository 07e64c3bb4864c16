from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from experiments.bandit.bench import BenchConfig, run_bench, run_one
from experiments.bandit.policies import POLICIES
from experiments.bandit.trace import metrics
from models.bandit_data import load_task, synthetic_linear_task
from service.cli import app as cli


@pytest.fixture(scope="module")
def task():
    return load_task("wine", seed=0)


def test_the_oracle_has_zero_regret_and_random_is_far_worse(task) -> None:
    oracle = metrics(task, run_one(task, POLICIES["oracle"], 0, "wine-oracle-s0"))
    assert oracle["regret"] == 0.0 and oracle["optimal_fraction"] == 1.0
    assert oracle["cumulative_reward"] == task.n_rounds
    rand = metrics(task, run_one(task, POLICIES["random"], 0, "wine-random-s0"))
    assert rand["regret"] > 0.4 * task.n_rounds


@pytest.mark.parametrize("policy", sorted(POLICIES))
def test_every_policy_runs_and_a_seed_reproduces_it_exactly(task, policy: str) -> None:
    spec = POLICIES[policy]
    first = run_one(task, spec, 3, f"wine-{policy}-s3")
    again = run_one(task, spec, 3, f"wine-{policy}-s3")
    np.testing.assert_array_equal(first.chosen, again.chosen)
    m = metrics(task, first)
    assert 0.0 <= m["optimal_fraction"] <= 1.0
    assert m["regret"] >= 0.0
    if policy != "oracle":
        assert m["cumulative_reward"] > 0.15 * task.n_rounds  # not stuck on a wrong arm


def test_linear_learners_beat_random_on_the_synthetic_task() -> None:
    task = synthetic_linear_task(np.random.default_rng(0), n_rounds=1500)
    regret = {
        p: metrics(task, run_one(task, POLICIES[p], 0, f"syn-{p}"))["regret"]
        for p in ("linucb-a1", "callinucb-iso", "mabwiser-linucb", "vw-squarecb", "random")
    }
    for policy in ("linucb-a1", "callinucb-iso", "mabwiser-linucb", "vw-squarecb"):
        assert regret[policy] < 0.3 * regret["random"], regret


def test_callinucb_refits_on_held_out_rounds_and_recalibration_lowers_its_error() -> None:
    task = synthetic_linear_task(np.random.default_rng(1), n_rounds=2000)
    trace = run_one(task, POLICIES["callinucb-iso"], 0, "syn-cal")
    m = metrics(task, trace)
    assert trace.n_refits >= 3
    assert m["calibration_error_recalibrated"] < m["calibration_error_raw"] / 5


def test_bench_writes_json_markdown_and_plots_for_any_csv(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    frame = pd.DataFrame(x, columns=["a", "b", "c"])
    frame["label"] = np.where(x[:, 0] + 0.3 * rng.normal(size=300) > 0, "yes", "no")
    frame.to_csv(tmp_path / "mine.csv", index=False)
    out = tmp_path / "out"
    config = BenchConfig(
        datasets=[str(tmp_path / "mine.csv"), "iris"],
        policies=["linucb-a0.3", "linucb-a1", "callinucb-iso", "random", "oracle"],
        seeds=2,
        horizon=300,
        out=out,
        search_dirs=[],
    )
    run_bench(config)
    results = json.loads((out / "results.json").read_text())
    assert {r["dataset"] for r in results} == {"mine", "iris"}
    for row in results:
        assert {
            "dataset",
            "policy",
            "seed",
            "metrics",
            "parameters",
            "wall_seconds",
            "version",
        } <= set(row)
    best = [r for r in results if r["policy"] == "linucb-best"]
    assert len(best) == 4 and all(r["best_alpha"] in (0.3, 1.0) for r in best)
    markdown = (out / "results.md").read_text()
    assert "| mine |" in markdown and "Does CalLinUCB beat LinUCB?" in markdown
    for png in ("regret_curves.png", "reliability.png"):
        assert (out / png).stat().st_size > 10_000


def test_cli_bench_bandit_runs(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli,
        [
            "bench",
            "bandit",
            "--datasets",
            "iris",
            "--policies",
            "linucb-a1,oracle",
            "--seeds",
            "1",
            "--horizon",
            "100",
            "--out",
            str(tmp_path),
            "--no-plots",
        ],
    )
    assert result.exit_code == 0, result.output
    assert len(json.loads((tmp_path / "results.json").read_text())) == 3  # + linucb-best
    bad = CliRunner().invoke(
        cli, ["bench", "bandit", "--datasets", "iris", "--policies", "nope", "--out", str(tmp_path)]
    )
    assert bad.exit_code != 0
