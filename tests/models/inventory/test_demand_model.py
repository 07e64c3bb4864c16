from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from caldec.models.datasets.favorita_synth import SynthConfig, generate
from caldec.models.errors import NotFittedError
from caldec.models.inventory.demand_model import DemandModel, DemandModelConfig
from caldec.models.inventory.features import WARMUP, design, item_scale, n_features, sales_features
from caldec.models.persistence import decode_state, encode_state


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
    restored = DemandModel.from_state(model.config, decode_state(encode_state(model.to_state())))
    np.testing.assert_allclose(restored.predict(data["test"][0])[0], test_mean, rtol=1e-6)
    assert restored.calibration_errors(test_mean, test_std, data["test"][1]) == errors
    np.testing.assert_array_equal(restored.variance_scale_, model.variance_scale_)


def test_an_unfitted_model_refuses_to_predict() -> None:
    with pytest.raises(NotFittedError):
        DemandModel(DemandModelConfig(n_features=3)).predict(np.zeros((1, 3)))


def _known(sd_factor: float, n: int = 20_000):
    """Forecasts whose mean is the truth and whose std is the true one times ``sd_factor``."""
    rng = np.random.default_rng(0)
    mean = rng.uniform(20, 200, size=(n, 5))
    true_sd = 0.2 * mean
    y = rng.normal(mean, true_sd)
    return mean, true_sd * sd_factor, y, true_sd


def test_a_well_specified_forecast_keeps_its_spread_and_looks_calibrated() -> None:
    mean, sd, y, _ = _known(1.0)
    model = DemandModel(DemandModelConfig(n_features=3)).fit_recalibration(mean, sd, y)
    np.testing.assert_allclose(model.variance_scale_, 1.0, atol=0.03)
    errors = model.calibration_errors(mean, sd, y)
    assert max(errors["raw"]) < 0.01 and max(errors["recalibrated"]) < 0.01


def test_a_far_too_narrow_forecast_is_widened_before_it_is_recalibrated() -> None:
    """MC dropout 17 times too narrow (as on the synthetic Favorita files): the PITs saturate,
    and without the variance scale the recalibrated samples could not reach the upper tail."""
    from caldec.models.inventory.planner import demand_samples

    mean, sd, y, true_sd = _known(1 / 17)
    model = DemandModel(DemandModelConfig(n_features=3)).fit_recalibration(mean, sd, y)
    np.testing.assert_allclose(model.variance_scale_, 17.0, rtol=0.03)
    errors = model.calibration_errors(mean, sd, y)
    assert min(errors["raw"]) > 1.0 and max(errors["recalibrated"]) < 0.01
    # the recalibrated samples of one forecast reach its true 95% quantile
    samples = demand_samples(
        mean[0], sd[0] * model.variance_scale_, 20_000, np.random.default_rng(1),
        model.recalibrators_,
    )  # fmt: skip
    np.testing.assert_allclose(
        np.percentile(samples, 95, axis=0), mean[0] + 1.645 * true_sd[0], rtol=0.03
    )


def test_a_few_points_at_the_std_floor_do_not_blow_the_scale_up() -> None:
    mean, sd, y, _ = _known(1 / 17)
    sd[:3, 0] = 1e-6  # three forecasts at predict()'s floor: |z| near 1e8
    model = DemandModel(DemandModelConfig(n_features=3)).fit_recalibration(mean, sd, y)
    assert 15 < model.variance_scale_[0] < 25  # 17 without them; 545,000 unclipped
