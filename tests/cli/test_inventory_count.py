"""``caldec inventory import`` and ``caldec inventory compare`` as a user runs them."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

from caldec.cli.main import app
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.count_choice import DISTRIBUTIONS

RETAIL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "retail"


def test_import_writes_the_files_and_says_what_it_read(tmp_path: Path) -> None:
    args = ["inventory", "import", "--csv", str(RETAIL / "cheese_weekly.csv.gz"),
            "--out", str(tmp_path), "--column", "store=retailer",
            "--column", "promotion=display"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "weekly file, 5555 rows, 88 store(s) x 1 item(s)" in result.output
    train = pd.read_csv(tmp_path / "train.csv")
    assert train["unit_sales"].sum() == pd.read_csv(RETAIL / "cheese_weekly.csv.gz")["units"].sum()
    assert (tmp_path / "prices.csv").is_file()
    assert json.loads((tmp_path / "import.json").read_text())["frequency"] == "weekly"


def test_import_refuses_a_bad_file_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("week,units\n1,5\n2,-3\n")
    result = CliRunner().invoke(
        app, ["inventory", "import", "--csv", str(bad), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2
    assert "line 3: units must not be negative" in result.output
    assert not (tmp_path / "o").exists()
    args = ["inventory", "import", "--csv", str(bad), "--out", str(tmp_path), "--column", "x"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2 and "FIELD=COLUMN" in result.output


def test_compare_writes_results_and_resumes(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write(SynthConfig(n_items=3, n_stores=1, start="2014-01-01", end="2015-03-31", seed=5), data)
    out = tmp_path / "out"
    args = ["inventory", "compare", "--data", str(data), "--out", str(out), "--items", "3",
            "--seeds", "2", "--arms", "heuristic,heuristic-true-mean", "--trees", "20",
            "--train-start", "2014-01-01", "--train-end", "2014-12-31",
            "--test-start", "2015-01-01", "--test-end", "2015-02-28"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "results.json").read_text())
    assert sorted((r["planner"], r["seed"]) for r in rows) == [
        ("heuristic", 0),
        ("heuristic", 1),
        ("heuristic-true-mean", 0),
        ("heuristic-true-mean", 1),
    ]
    assert "eq. 2 recalibrated" in (out / "results.md").read_text()
    assert (out / "compare.png").stat().st_size > 1000
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "--resume" in again.output
    resumed = CliRunner().invoke(app, [*args, "--resume", "--seeds", "3"])
    assert resumed.exit_code == 0, resumed.output
    assert len(json.loads((out / "results.json").read_text())) == 6
    assert len(list(out.glob("demand-v*.npz"))) == 1  # the resumed run kept its forecaster
    assert {r["parameters"]["planner"]["optimizer"] for r in rows} == {"combined"}  # the default
    unknown = CliRunner().invoke(app, [*args, "--resume", "--optimizer", "annealing"])
    assert unknown.exit_code == 2 and "--optimizer must be one of" in unknown.output
    mixed = CliRunner().invoke(app, [*args, "--resume", "--optimizer", "random_shooting"])
    assert mixed.exit_code == 2 and "holds runs of another --optimizer" in mixed.output
    served = json.loads((out / "demand-v1.json").read_text())["config"]
    assert "Its days ahead:" in (out / "results.md").read_text()
    other_days = {"copula": "independent", "independent": "copula"}[served["scenarios"]]
    other = next(d for d in DISTRIBUTIONS if d != served["distribution"])
    for flag, value in (("--scenarios", other_days), ("--distribution", other)):
        refused = CliRunner().invoke(app, [*args, "--resume", flag, value])
        assert refused.exit_code == 2 and f"serves {served[flag[2:]]}, not {value}" in (
            refused.output
        )
    assert served["choice_optimizer"] == "random_shooting"  # the default
    refused = CliRunner().invoke(app, [*args, "--resume", "--choice-optimizer", "combined"])
    assert refused.exit_code == 2 and "chose with random_shooting, not combined" in refused.output


def test_compare_can_make_the_held_out_choice_with_the_server_s_search(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write(SynthConfig(n_items=2, n_stores=1, start="2014-01-01", end="2015-03-31", seed=5), data)
    out = tmp_path / "out"
    args = ["inventory", "compare", "--data", str(data), "--out", str(out), "--items", "2",
            "--seeds", "1", "--arms", "heuristic", "--trees", "20",
            "--choice-optimizer", "combined", "--train-start", "2014-01-01",
            "--train-end", "2014-12-31", "--test-start", "2015-01-01",
            "--test-end", "2015-02-28"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "demand-v1.json").read_text())
    assert meta["config"]["choice_optimizer"] == "combined"
    check = meta["metrics"]["distribution_check"]
    assert check["optimizer"] == "combined" and check["chosen"] in check["rewards"]
    bad = CliRunner().invoke(app, [*args, "--choice-optimizer", "annealing"])
    assert bad.exit_code == 2 and "--choice-optimizer must be one of" in bad.output


def test_train_with_the_count_recipe_writes_an_artifact_that_says_so(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write(SynthConfig(n_items=2, n_stores=2, start="2014-01-01", end="2015-03-31", seed=6), data)
    args = ["inventory", "train", "--recipe", "count-gbm", "--data", str(data), "--items", "2",
            "--by", "store", "--out", str(tmp_path / "art"), "--train-start", "2014-01-01",
            "--train-end", "2014-12-31", "--test-start", "2015-01-01",
            "--test-end", "2015-03-01"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "art" / "demand-v1.json").read_text())
    assert meta["recipe"] == "count-gbm" and meta["metrics"]["by"] == "store"
    assert len(meta["metrics"]["test"]["eq2_recalibrated"]) == 5
    check = meta["metrics"]["distribution_check"]  # auto: the planner's held-out choice
    assert meta["config"]["distribution"] == check["chosen"] in check["rewards"]
    assert meta["config"]["scenarios"] == check["scenarios"]["chosen"]
    assert sorted(check["scenarios"]["rewards"]) == ["copula", "independent"]
    assert check["scenarios"]["rewards"]["copula"] == check["rewards"][check["chosen"]]
    bad = CliRunner().invoke(app, [*args[:2], "--recipe", "magic", *args[4:]])
    assert bad.exit_code == 2 and "--recipe must be paper or count-gbm" in bad.output
    fixed = CliRunner().invoke(app, [*args, "--distribution", "poisson", "--scenarios", "copula"])
    assert fixed.exit_code == 0, fixed.output
    meta = json.loads((tmp_path / "art" / "demand-v2.json").read_text())
    assert meta["config"]["distribution"] == "poisson" and meta["config"]["scenarios"] == "copula"
    assert "distribution_check" not in meta["metrics"]
    days = CliRunner().invoke(app, [*args, "--distribution", "poisson"])  # the days still chosen
    assert days.exit_code == 0, days.output
    meta = json.loads((tmp_path / "art" / "demand-v3.json").read_text())
    check = meta["metrics"]["distribution_check"]
    assert list(check["rewards"]) == ["poisson"] and meta["config"]["distribution"] == "poisson"
    assert meta["config"]["scenarios"] == check["scenarios"]["chosen"]
    for flag, value in (("--distribution", "gauss"), ("--scenarios", "linked")):
        unknown = CliRunner().invoke(app, [*args, flag, value])
        assert unknown.exit_code == 2 and f"{flag} must be one of" in unknown.output
    assert not (tmp_path / "art" / "demand-v4.json").exists()


def test_the_cli_offers_exactly_the_model_s_distributions_and_scenarios() -> None:
    from caldec.cli.inventory import DISTRIBUTIONS as offered
    from caldec.cli.inventory import SCENARIOS as offered_days
    from caldec.models.inventory.count_choice import DISTRIBUTIONS as MODEL
    from caldec.models.inventory.count_choice import SCENARIOS as MODEL_DAYS

    assert offered == ("auto", *MODEL) and offered_days == ("auto", *MODEL_DAYS)
