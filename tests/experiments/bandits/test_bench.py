from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rich.console import Console
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from caldec.experiments.bandits.bench import BenchConfig, run_bench, run_one
from caldec.experiments.bandits.policies import INLINE, POLICIES, PolicySpec
from caldec.experiments.bandits.trace import metrics
from caldec.models.datasets.bandit_tasks import load_task, synthetic_linear_task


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
        for p in ("linucb-a1", "callinucb-a1", "mabwiser-linucb", "vw-squarecb", "random")
    }
    for policy in ("linucb-a1", "callinucb-a1", "mabwiser-linucb", "vw-squarecb"):
        assert regret[policy] < 0.3 * regret["random"], regret


@pytest.mark.parametrize(
    ("policy", "tolerance"), [("callinucb-a1", 0.15), ("callinucb-holdout", 0.25)]
)
def test_callinucb_on_a_well_specified_stream_is_calibrated_and_explores_like_linucb(
    policy: str, tolerance: float
) -> None:
    """Its forecast is right, so the recalibrator stays near the identity: both calibration
    errors are small and the effective z stays near alpha (1). A holdout refit calibrates on
    a fifth of the window only (200 points), so its z is noisier."""
    task = synthetic_linear_task(np.random.default_rng(1), n_rounds=2000)
    trace = run_one(task, POLICIES[policy], 0, "syn-cal", prefix="syn-s0")
    m = metrics(task, trace)
    assert trace.n_refits >= 3
    assert m["calibration_error_raw"] < 0.05 and m["calibration_error_recalibrated"] < 0.05
    assert abs(m["effective_z_mean"] - 1.0) < tolerance
    # and it explores as LinUCB with the same noise model does: the same arm on nearly every
    # round (the same event ids, so the same tie-breaks), and about the same regret
    linucb = run_one(task, POLICIES["linucb-noise-a1"], 0, "syn-lin", prefix="syn-s0")
    assert np.mean(trace.chosen == linucb.chosen) > 0.95
    assert m["regret"] == pytest.approx(metrics(task, linucb)["regret"], rel=0.1)


def test_on_0_1_rewards_the_recalibrator_narrows_the_too_wide_unit_noise_prior(task) -> None:
    """Wine's 0/1 rewards have noise far below the prior's 1 while an arm has fewer rewards
    than features: the prequential forecasts are too wide and the bound is narrowed."""
    trace = run_one(task, POLICIES["callinucb-a1"], 0, "wine-cal", prefix="wine-s0")
    assert trace.n_refits >= 1
    assert metrics(task, trace)["effective_z_mean"] < 0.7


def test_recalibration_lowers_the_calibration_error_of_a_misspecified_forecast() -> None:
    """A forecast that assumes unit noise on a stream with noise 0.5 is too wide; the
    recalibrated PITs are close to uniform and the bound about halves."""
    task = synthetic_linear_task(np.random.default_rng(2), n_rounds=2000)
    spec = PolicySpec(
        "unit-noise", "caldec", {"algorithm": "callinucb", "estimate_noise": False, **INLINE}
    )
    m = metrics(task, run_one(task, spec, 0, "syn-unit", prefix="syn-s0"))
    assert m["calibration_error_raw"] > 0.2
    assert m["calibration_error_recalibrated"] < m["calibration_error_raw"] / 10
    assert 0.35 < m["effective_z_mean"] < 0.65


def test_policies_of_a_seed_share_event_ids_and_tie_breaks(task) -> None:
    """CalLinUCB before its first refit is LinUCB with its noise model: with the same event ids
    the two make the same decisions until then."""
    short = task.head(40)  # fewer rewards than the first refit needs
    lin = run_one(short, POLICIES["linucb-noise-a1"], 0, "a", prefix="wine-s0")
    cal = run_one(short, POLICIES["callinucb-a1"], 0, "b", prefix="wine-s0")
    np.testing.assert_array_equal(lin.chosen, cal.chosen)


def test_bench_writes_json_markdown_and_plots_for_any_csv(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    frame = pd.DataFrame(x, columns=["a", "b", "c"])
    frame["label"] = np.where(x[:, 0] + 0.3 * rng.normal(size=300) > 0, "yes", "no")
    frame.to_csv(tmp_path / "mine.csv", index=False)
    out = tmp_path / "out"
    config = BenchConfig(
        datasets=[str(tmp_path / "mine.csv"), "iris"],
        policies=["linucb-a0.3", "linucb-a1", "callinucb-a1", "random", "oracle"],
        seeds=2,
        horizon=300,
        out=out,
        search_dirs=[],
        jobs=2,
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
    assert "| mine |" in markdown and "replace tuning alpha?" in markdown
    for png in ("regret_curves.png", "reliability.png", "effective_z.png"):
        assert (out / png).stat().st_size > 10_000
        assert f"`{png}`" in markdown
    assert ("figure4.png" in markdown) == (out / "figure4.png").exists()
    runs = (out / "runs.jsonl").read_text().splitlines()
    assert len(runs) == 2 * 2 * 5  # every run on disk as it finished


def test_bench_resumes_from_the_runs_on_disk(tmp_path: Path) -> None:
    config = BenchConfig(
        datasets=["iris"],
        policies=["linucb-a1", "random"],
        seeds=2,
        horizon=100,
        out=tmp_path,
        search_dirs=[],
        plots=False,
    )
    first = run_bench(config)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    kept = json.loads(lines[0])
    kept["wall_seconds"] = -1.0  # a marker: a resumed run must not play this one again
    (tmp_path / "runs.jsonl").write_text(json.dumps(kept) + "\n")
    again = run_bench(BenchConfig(**{**config.__dict__, "resume": True}))
    marked = [r for r in again if r["wall_seconds"] == -1.0 and r["policy"] == kept["policy"]]
    assert len(marked) == 1 and len(again) == len(first)
    timing = {"seconds", "ms_per_1000_decisions"}

    def decided(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r["metrics"].items() if k not in timing} for r in rows]

    assert decided(again) == decided(first)
    # resumed with a seed-1 run on disk (not played again): the bar counts it as done
    later = next(json.loads(line) for line in lines if json.loads(line)["seed"] == 1)
    (tmp_path / "runs.jsonl").write_text(json.dumps(later) + "\n")
    console = Console(record=True, width=200, force_terminal=False)
    run_bench(BenchConfig(**{**config.__dict__, "resume": True}), console=console)
    assert "4/4" in console.export_text() and "3/3" not in console.export_text()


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
