from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from models.datasets.favorita_synth import SynthConfig, generate
from models.inventory.demand_model import DemandModel, DemandModelConfig
from models.inventory.features import WARMUP, design, item_scale, n_features, sales_features


def test_sales_features_are_lags_and_rolling_means() -> None:
    scaled = np.arange(30, dtype=float)[:, None]
    f = sales_features(scaled)
    np.testing.assert_array_equal(f[10, 0, :4], [10, 9, 8, 7])
    assert f[10, 0, 4] == pytest.approx(np.mean(np.arange(4, 11)))  # 7-day mean
    assert f[29, 0, 6] == pytest.approx(np.mean(np.arange(2, 30)))  # 28-day mean


def test_design_aligns_targets_with_the_next_days() -> None:
    dates = pd.date_range("2016-01-01", periods=60, freq="D")
    demand = np.arange(120, dtype=float).reshape(60, 2)
    scale = item_scale(demand)
    x, y, valid = design(demand, dates, scale, horizon=5)
    assert x.shape == (60, 2, n_features()) and y.shape == (60, 2, 5)
    assert valid.sum() == 60 - WARMUP - 5
    np.testing.assert_allclose(y[30, 1, 2] * scale[1], demand[33, 1])


@pytest.fixture(scope="module")
def panel() -> tuple[np.ndarray, pd.DatetimeIndex]:
    train, _, _ = generate(
        SynthConfig(n_items=8, n_stores=1, start="2015-01-01", end="2016-06-30", seed=1)
    )
    daily = train[train["unit_sales"] > 0].pivot_table(
        index="date", columns="item_nbr", values="unit_sales", aggfunc="sum"
    )
    dates = pd.date_range("2015-01-01", "2016-06-30", freq="D")
    daily = daily.reindex(dates.strftime("%Y-%m-%d")).fillna(0.0)
    return daily.to_numpy(), dates


def test_mc_dropout_forecasts_are_recalibrated_per_day_ahead_on_held_out_days(panel) -> None:
    demand, dates = panel
    scale = item_scale(demand[:400])
    x, y, valid = design(demand, dates, scale)
    split = {
        "train": valid & (np.arange(dates.size) < 380),
        "cal": valid & (np.arange(dates.size) >= 380) & (np.arange(dates.size) < 470),
        "test": valid & (np.arange(dates.size) >= 470),
    }
    data = {k: (x[m].reshape(-1, x.shape[2]), y[m].reshape(-1, 5)) for k, m in split.items()}
    model = DemandModel(DemandModelConfig(n_features=n_features(), epochs=6, mc_samples=30))
    losses: list[float] = []
    model.fit(*data["train"], progress=lambda epoch, loss: losses.append(loss))
    assert losses[-1] < losses[0]
    mean, std = model.predict(data["cal"][0])
    assert np.all(std > 0)
    model.fit_recalibration(mean, std, data["cal"][1])
    test_mean, test_std = model.predict(data["test"][0])
    errors = model.calibration_errors(test_mean, test_std, data["test"][1])
    assert all(r < raw / 2 for r, raw in zip(errors["recalibrated"], errors["raw"], strict=True))
    again = model.predict(data["test"][0])
    np.testing.assert_array_equal(again[0], test_mean)  # the dropout draws are seeded
