"""docs/ope's checks (experiments/ope): the Open Bandit Dataset check on the shipped logs, the
nearest-in-time BTS propensities on a log whose answer is known, and the report files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caldec.experiments.ope import obd_check, report

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"


def test_bts_distribution_takes_the_propensity_logged_nearest_in_time(tmp_path: Path) -> None:
    bts = pd.DataFrame(
        {
            "timestamp": pd.to_datetime([0, 10, 5], unit="s"),
            "item_id": [0, 0, 1],
            "position": [1, 1, 1],
            "propensity_score": [0.2, 0.6, 0.4],
        }
    )
    target = pd.DataFrame({"timestamp": pd.to_datetime([1, 9], unit="s"), "position": [1, 1]})
    bts.to_csv(tmp_path / "bts.csv", index=False)
    target.to_csv(tmp_path / "target.csv", index=False)
    dist = obd_check.bts_distribution(tmp_path / "bts.csv", tmp_path / "target.csv", 3)
    # second 1: item 0 as logged at second 0 (0.2), item 1 (0.4); second 9: item 0 at second 10
    # (0.6); item 2 was never shown there: 0. Each round renormalised over the position.
    np.testing.assert_allclose(dist, [[0.2 / 0.6, 0.4 / 0.6, 0.0], [0.6, 0.4, 0.0]])


@pytest.mark.skipif(not (DATA / "obd").is_dir(), reason="../shared/data/obd is not here")
def test_on_the_open_bandit_dataset_unbiased_estimates_cover_the_other_logs_truth(
    tmp_path: Path,
) -> None:
    result = obd_check.run_obd_check(DATA / "obd", resamples=200, seed=0, hybrid=False)
    assert result["rounds"] == {"random": 10_000, "bts": 10_000} and result["n_actions"] == 80
    for key in ("uniform_from_bts", "bts_from_random"):
        part = result[key]
        truth = part["truth"]["value"]
        for name in ("ips", "snips", "dr"):  # unbiased, or nearly: their intervals cover it
            est = part["estimates"][name]
            assert est["low"] <= truth <= est["high"], (key, name, est, truth)
    # the direct method's ridge model is biased here, and its narrow interval shows it
    dm = result["uniform_from_bts"]["estimates"]["dm"]
    assert dm["high"] - dm["low"] < 0.2 * result["uniform_from_bts"]["truth"]["value"]
    obd_check.write(result, tmp_path)
    assert json.loads((tmp_path / "results.json").read_text())["n_actions"] == 80
    text = (tmp_path / "results.md").read_text()
    assert text.count("| IPS |") == 2 and "covers the truth" in text
    assert (tmp_path / "obd.png").stat().st_size > 10_000


@pytest.mark.skipif(not (DATA / "obd").is_dir(), reason="../shared/data/obd is not here")
def test_hybrid_and_disjoint_candidates_are_valued_on_the_random_log(tmp_path: Path) -> None:
    """The first 600 rounds (a smoke run of experiments/ope/obd_hybrid.py): items described by
    9 numbers each, every candidate valued by every estimator, the report and its picture."""
    import dataclasses

    from caldec.experiments.ope import obd_hybrid
    from caldec.models.ope.obd import read_obd

    features = obd_hybrid.item_features(DATA / "obd" / obd_hybrid.ITEMS_FILE, 80)
    assert features.shape == (80, 9) and np.all(features[:, -1] == 1.0)
    assert abs(features[:, 0].mean()) < 1e-12 and np.all(features[:, 1:8].sum(axis=1) == 1.0)
    logs = []
    for name in obd_check.FILES:
        log = read_obd(DATA / "obd" / name)
        fields = ("contexts", "actions", "rewards", "pscores", "event_ids", "positions")
        logs.append(dataclasses.replace(log, **{f: getattr(log, f)[:600] for f in fields}))
    config = obd_check.BootstrapConfig(n_resamples=50, seed=0)
    part = obd_hybrid.run_hybrid_check(DATA / "obd", logs[0], logs[1], config)
    assert part["context_features"] == 27 and set(part["candidates"]) == set(obd_hybrid.CANDIDATES)
    for result in part["candidates"].values():
        assert set(result["estimates"]) == set(obd_hybrid.ESTIMATORS)
        ips = result["estimates"]["ips"]
        assert ips["low"] <= ips["value"] <= ips["high"] and ips["ess"] > 0
    text = "\n".join(obd_hybrid.markdown(part))
    assert text.count("| LinUCB, hybrid |") == 1 and "logged policies' own values" in text
    obd_hybrid.plot(part, tmp_path / "hybrid.png")
    assert (tmp_path / "hybrid.png").stat().st_size > 10_000


def test_the_report_has_a_row_per_candidate_and_estimator_and_its_warnings(
    tmp_path: Path,
) -> None:
    def est(value: float) -> dict[str, float]:
        return {"value": value, "low": value - 0.1, "high": value + 0.1, "ess": 42.0, "level": 0.9}

    result = {
        "n_rounds": 100, "n_actions": 3, "logged_value": 0.5, "min_pscore": 0.05,
        "notes": ["2 rounds without a propensity were left out"],
        "candidates": [
            {"name": "greedy", "estimates": {"ips": est(0.4), "dr": est(0.45)},
             "diagnostics": {"warnings": ["the effective sample size is small"]}},
            {"name": "uniform", "estimates": {"ips": est(0.33)}, "diagnostics": {"warnings": []}},
        ],
    }  # fmt: skip
    text = report.markdown(result, "Check")
    assert text.startswith("# Check\n") and "interval (90%)" in text
    assert "| greedy | IPS | 0.4000 | [0.3000, 0.5000] | 42 |" in text
    assert "| greedy | DR | 0.4500 |" in text and "| uniform | IPS | 0.3300 |" in text
    assert "- greedy: the effective sample size is small" in text
    assert "- note: 2 rounds without a propensity were left out" in text
    report.write(result, tmp_path, "Check")
    assert json.loads((tmp_path / "results.json").read_text()) == result
    assert (tmp_path / "results.md").read_text() == text
    assert (tmp_path / "ope.png").stat().st_size > 5_000
