from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from caldec.experiments.inventory.table2 import run_planner
from caldec.models.datasets.favorita import load_favorita
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.demand_model import DemandModelConfig
from caldec.models.inventory.features import n_features
from caldec.models.inventory.forecaster import load, save, train_forecaster
from caldec.models.inventory.planner import PlannerConfig


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("favorita")
    write(SynthConfig(n_items=6, n_stores=1, start="2013-06-01", end="2016-08-31", seed=2), data)
    panel = load_favorita(data, n_items=6)
    config = DemandModelConfig(n_features=n_features(), epochs=3, mc_samples=20)
    return panel, train_forecaster(panel, config)


def test_training_recalibrates_on_held_out_days_and_lowers_test_calibration_error(trained) -> None:
    _, forecaster = trained
    m = forecaster.metrics
    assert m["n_train"] > 0 and m["n_calibration"] > 0
    raw, recal = m["test_calibration_error_raw"], m["test_calibration_error_recalibrated"]
    assert len(raw) == 5 and all(r < 0.5 * w for r, w in zip(recal, raw, strict=True))


def test_artifacts_are_versioned_and_load_back(trained, tmp_path: Path) -> None:
    panel, forecaster = trained
    first, second = save(forecaster, tmp_path), save(forecaster, tmp_path)
    assert (first.name, second.name) == ("demand-v1.npz", "demand-v2.npz")
    restored = load(second)
    x = np.random.default_rng(0).normal(size=(4, n_features()))
    np.testing.assert_allclose(
        restored.forecast(x, np.arange(4))[0], forecaster.forecast(x, np.arange(4))[0], rtol=1e-6
    )
    assert restored.items == forecaster.items
    np.testing.assert_allclose(restored.variance_scale, forecaster.variance_scale)
    assert np.all(forecaster.variance_scale > 1)  # MC dropout is too narrow on these files


def test_the_three_planners_walk_the_test_period(trained) -> None:
    panel, forecaster = trained
    quick = PlannerConfig(n_candidates=200, n_samples=30)
    results = {
        p: run_planner(panel, forecaster, p, seed=0, items=2, config=quick)
        for p in ("calibrated", "uncalibrated", "heuristic")
    }
    for r in results.values():
        m = r["metrics"]
        assert r["days"] == 92 and m["shipped"] > 0
        assert m["reward"] == -(m["wasted"] + m["stockouts"])


def test_the_refitting_arm_refits_on_what_it_has_seen(trained) -> None:
    panel, forecaster = trained
    quick = PlannerConfig(n_candidates=200, n_samples=30)
    before = list(forecaster.model.recalibrators_)
    r = run_planner(panel, forecaster, "calibrated", seed=0, items=6, config=quick, refit_every=30)
    refits = r["parameters"]["refits"]
    assert r["planner"] == "calibrated-refit" and len(refits) == 3  # days 30, 60 and 90
    # each refit saw every order of the test days before it (6 items a day) and none of its own
    assert [f["orders"] for f in refits] == [30 * 6, 60 * 6, 90 * 6]
    assert all(f["newest"] < f["day"] for f in refits)
    days = sorted({f["day"] for f in refits})
    assert len(days) == 3 and all("accepted" in f for f in refits)
    assert forecaster.model.recalibrators_ == before  # the caller's forecaster is untouched
