"""The count forecaster on synthetic files whose true demand is a negative binomial by store:
it must look calibrated on the test months, use the promotions it is told about, round-trip
through its artifact, and a planner given the true distribution must beat one given a too
narrow one."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from caldec.experiments.inventory.count_arms import run_count_arm
from caldec.models.datasets.favorita import Calendar, load_panel
from caldec.models.datasets.favorita_synth import SynthConfig, true_demand, write
from caldec.models.datasets.known_ahead import load_known_ahead
from caldec.models.errors import ModelInputError
from caldec.models.inventory import count_artifact
from caldec.models.inventory import count_forecaster as cf
from caldec.models.inventory.count_calibration import by_day_and_series
from caldec.models.inventory.count_features import NAMES
from caldec.models.inventory.count_serving import KnownAheadInputs, count_forecast
from caldec.models.inventory.planner import PlannerConfig
from caldec.models.inventory.replenishment import PAPER_RULES

CALENDAR = Calendar("2014-04-01", "2015-05-31", "2015-06-01", "2015-10-15")
SHORT = Calendar("2014-04-01", "2015-05-31", "2015-06-01", "2015-06-21")  # 4 weeks of play
SYNTH = SynthConfig(n_items=12, n_stores=2, start="2014-01-01", end="2015-10-31", seed=3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("synth")
    write(SYNTH, folder)
    panel = load_panel(folder, n_items=12, calendar=CALENDAR, by_store=True)
    known = load_known_ahead(folder, panel)
    model = cf.train_count_forecaster(panel, known, cf.CountModelConfig(n_trees=150), CALENDAR)
    return {"folder": folder, "panel": panel, "known": known, "model": model}


def test_well_specified_demand_looks_calibrated_on_the_test_months(trained: dict[str, Any]) -> None:
    test = trained["model"].metrics["test"]
    assert max(test["eq2_served"]) <= 0.02
    assert max(test["eq2_recalibrated"]) <= 0.02
    assert min(test["eq2_raw"]) > 0.05  # the Poisson of NB(3) demand is not calibrated
    assert test["log_score_served"] < test["log_score_poisson"]
    size = trained["model"].metrics["median_negbin_size"]
    assert len(size) == 5 and all(1.0 < s < 8.0 for s in size)  # the files' shape is 3


def test_a_promotion_raises_the_forecast(trained: dict[str, Any]) -> None:
    model, panel, known = trained["model"], trained["panel"], trained["known"]
    day = np.flatnonzero(CALENDAR.test_days(panel.dates))[:10]
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, day, 5)
    promo = NAMES.index("promo")
    on, off = x.copy(), x.copy()
    on[:, promo], off[:, promo] = 1.0, 0.0
    ratio = model.mean(on, k).sum() / model.mean(off, k).sum()
    assert ratio > 1.2  # the files lift sales 1.3-2x on promotion


def test_artifact_round_trip_forecasts_the_same(trained: dict[str, Any], tmp_path: Path) -> None:
    model, panel, known = trained["model"], trained["panel"], trained["known"]
    loaded = count_artifact.load(count_artifact.save(model, tmp_path))
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, np.array([500, 501]), 5)
    mu, size = model.forecast(x, k)
    np.testing.assert_array_equal(loaded.forecast(x, k)[0], mu)
    np.testing.assert_array_equal(loaded.forecast(x, k)[1], size)
    a = model.paths(mu[0], size[0], 40, np.random.default_rng(1))
    b = loaded.paths(mu[0], size[0], 40, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert loaded.metrics["recipe"] == cf.RECIPE


def test_planner_given_the_true_distribution_beats_one_given_a_too_narrow_one(
    trained: dict[str, Any],
) -> None:
    """MPC on the files' true negative binomials against MPC on the model's own Poisson (the
    uncalibrated arm): the spread alone must matter. (MPC given the truth does *not* beat the
    heuristic given the true mean on these slow series; docs/table2/count/README.md.)"""
    truth = true_demand(SYNTH)
    config = PlannerConfig(n_candidates=1500, n_samples=150)
    args = (trained["panel"], trained["known"], trained["model"], PAPER_RULES, SHORT, config)
    oracle = run_count_arm("oracle", 0, *args, truth=truth)
    narrow = run_count_arm("uncalibrated", 0, *args, truth=truth)
    calibrated = run_count_arm("calibrated", 0, *args, truth=truth)
    assert oracle["metrics"]["reward"] > narrow["metrics"]["reward"]
    assert calibrated["metrics"]["reward"] > narrow["metrics"]["reward"]


def test_a_seed_reproduces_a_calibrated_run(trained: dict[str, Any]) -> None:
    config = PlannerConfig(n_candidates=300, n_samples=50)
    args = (trained["panel"], trained["known"], trained["model"], PAPER_RULES, SHORT, config)
    first = run_count_arm("calibrated", 0, *args)
    assert run_count_arm("calibrated", 0, *args)["metrics"] == first["metrics"]
    assert run_count_arm("calibrated", 1, *args)["metrics"] != first["metrics"]


def test_refit_arm_refits_weekly_on_what_it_has_seen(trained: dict[str, Any]) -> None:
    config = PlannerConfig(n_candidates=200, n_samples=40)
    args = (trained["panel"], trained["known"], trained["model"], PAPER_RULES, CALENDAR, config)
    row = run_count_arm("calibrated-refit", 0, *args)
    refits = row["forecast"]["refits"]
    assert len(refits) >= 15  # 137 test days, every 7 once 4 days of outcomes are in
    assert refits[0]["day"] > "2015-06-07"  # nothing refit before outcomes arrive
    assert all(len(r["per_day_ahead"]) == 5 for r in refits)
    assert max(row["forecast"]["eq2"]) <= 0.02  # still calibrated on well-specified demand


def test_a_series_ten_times_its_training_level_is_forecast_near_ten_times(
    trained: dict[str, Any],
) -> None:
    # trees cannot extrapolate: the forecast is a multiple of the series' recent level
    model, panel, known = trained["model"], trained["panel"], trained["known"]
    day = np.flatnonzero(CALENDAR.test_days(panel.dates))[:10]
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, day, 5)
    grown = x.copy()
    grown[:, cf.SALES] *= 10.0
    ratio = model.mean(grown, k).sum() / model.mean(x, k).sum()
    assert 7.0 < ratio < 13.0


def test_fourteen_months_of_training_leave_the_day_of_year_out(trained: dict[str, Any]) -> None:
    model, panel, known = trained["model"], trained["panel"], trained["known"]
    assert model.config.yearly is False and "doy_sin" not in model.metrics["features"]
    unused = model.booster.feature_importance()[cf.YEARLY]
    assert unused.tolist() == [0, 0]  # trained without it, not only blanked when serving
    day = np.flatnonzero(CALENDAR.test_days(panel.dates))[:5]
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, day, 5)
    moved = x.copy()
    moved[:, cf.YEARLY] = [0.3, -0.9]
    np.testing.assert_array_equal(model.mean(moved, k), model.mean(x, k))
    assert cf.config_from({"horizon": 5}).yearly is True  # artifacts from before the rule


def _corrected(model: cf.CountForecaster) -> cf.CountForecaster:
    """The model with its level correction on, whatever its guard chose."""
    return dataclasses.replace(model, config=dataclasses.replace(model.config, level_window=28))


def test_well_specified_demand_keeps_its_level_factors_near_one(trained: dict[str, Any]) -> None:
    model, panel, known = _corrected(trained["model"]), trained["panel"], trained["known"]
    days = np.flatnonzero(CALENDAR.test_days(panel.dates))
    factors = model.level_factors(panel, known, days)
    assert factors.shape == (days.size, len(panel.items))
    assert 0.93 < float(np.median(factors)) < 1.07
    assert np.mean((factors > 0.8) & (factors < 1.25)) > 0.9
    assert cf.config_from({}).level_window == 0  # artifacts from before the correction


def test_the_guard_serves_the_correction_only_where_it_lowers_the_error(
    trained: dict[str, Any],
) -> None:
    """On these unbiased files the factor is noise; the check is stored and its choice kept."""
    model = trained["model"]
    check = model.metrics["level_check"]
    assert check["served"] == (check["mae_with"] < check["mae_without"])
    assert model.config.level_window == (28 if check["served"] else 0)
    assert check["mae_with"] > 0.97 * check["mae_without"]  # nothing much to correct here


def test_demand_that_halves_after_training_is_forecast_lower_once_the_window_sees_it(
    trained: dict[str, Any],
) -> None:
    """The trees' lags see the drop too; the correction must bring the forecast closer still."""
    model, panel, known = _corrected(trained["model"]), trained["panel"], trained["known"]
    start = int(np.flatnonzero(CALENDAR.test_days(panel.dates))[0])
    halved = dataclasses.replace(panel, demand=panel.demand.copy())
    halved.demand[start:] *= 0.5
    days = np.arange(start + 7, start + 21)
    np.testing.assert_array_equal(  # the first test day's window holds no halved day yet
        model.level_factors(halved, known, np.array([start])),
        model.level_factors(panel, known, np.array([start])),
    )
    factors = model.level_factors(halved, known, days)
    assert float(np.median(factors)) < 0.85
    x, y, _, k, _ = cf.panel_rows(halved, known, model.info, days, 5)
    target = (y * model.info.scale[k]).reshape(-1, 5)
    plain, _ = model.forecast(x, k)
    corrected, _ = model.forecast(x, k, factors.ravel())
    assert np.abs(corrected - target).mean() < np.abs(plain - target).mean()
    assert abs(corrected.sum() / target.sum() - 1) < abs(plain.sum() / target.sum() - 1)


def _served(model: cf.CountForecaster, panel: Any, known: Any, day: int, series: np.ndarray,
            days: int = 56, promo_days: int = 56) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``count_forecast`` (what ``POST /orders`` runs) from ``days`` of history (``NaN`` on
    the left up to 56, as the server pads it) and ``promo_days`` of promotions."""
    history = np.full((series.size, 56), np.nan)
    history[:, 56 - days :] = panel.demand[day - days : day, series].T
    promos = np.full((series.size, 56), np.nan)
    promos[:, 56 - promo_days :] = known.promo[day - promo_days : day, series].T
    prices = None if known.price is None else known.price[day - 56 : day, series].T
    ahead = None if known.price is None else known.price[day : day + 5, series].T
    inputs = KnownAheadInputs(known.promo[day : day + 5, series].T, promos, ahead, prices)
    return count_forecast(model, series, history, panel.dates[day], inputs)


def _in_process(model: cf.CountForecaster, panel: Any, known: Any, day: int,
                level: bool = True) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, np.array([day]), 5)
    factors = model.level_factors(panel, known, np.array([day])).ravel() if level else None
    return model.forecast(x, k, factors)  # type: ignore[no-any-return]


def test_the_server_computes_the_in_process_level_correction(trained: dict[str, Any]) -> None:
    """For all series at once and one at a time; a 40-day history gives a partial correction,
    28 days (or promotions of 28 days only) none."""
    model, panel, known = _corrected(trained["model"]), trained["panel"], trained["known"]
    day = int(np.flatnonzero(CALENDAR.test_days(panel.dates))[3])
    every = np.arange(len(panel.items))
    expected = _in_process(model, panel, known, day)
    served = _served(model, panel, known, day, every)
    np.testing.assert_array_equal(served[0], expected[0])
    np.testing.assert_array_equal(served[1], expected[1])
    for s in (0, 5):
        np.testing.assert_array_equal(_served(model, panel, known, day, np.array([s]))[0][0],
                                      expected[0][s])  # fmt: skip
    plain = _in_process(model, panel, known, day, level=False)[0]
    for kw in ({"days": 28}, {"promo_days": 28}):
        np.testing.assert_array_equal(_served(model, panel, known, day, every, **kw)[0], plain)
    partial = _served(model, panel, known, day, every, days=40)[0]
    assert not np.array_equal(partial, plain) and not np.array_equal(partial, expected[0])


def test_with_prices_the_server_reads_the_past_prices_it_is_sent(trained: dict[str, Any]) -> None:
    panel = trained["panel"]
    rng = np.random.default_rng(0)
    price = rng.uniform(2.0, 3.0, size=panel.demand.shape)
    known = dataclasses.replace(trained["known"], price=price)
    model = _corrected(
        cf.train_count_forecaster(panel, known, cf.CountModelConfig(n_trees=40), CALENDAR)
    )
    day = int(np.flatnonzero(CALENDAR.test_days(panel.dates))[3])
    every = np.arange(len(panel.items))
    np.testing.assert_array_equal(
        _served(model, panel, known, day, every)[0], _in_process(model, panel, known, day)[0]
    )


def test_on_well_specified_demand_the_planner_chooses_a_negative_binomial(
    trained: dict[str, Any],
) -> None:
    """The files' demand is NB(3) by store: the held-out choice (``count_choice``) must not
    serve the model's Poisson, and it serves the candidate that earned most."""
    model = trained["model"]
    check = model.metrics["distribution_check"]
    assert set(check["rewards"]) == {"negbin", "negbin-constant", "poisson"}
    assert check["chosen"] == max(check["rewards"], key=check["rewards"].get)
    assert check["chosen"] != "poisson" and check["optimizer"] == "random_shooting"
    assert model.config.distribution == check["chosen"] == model.metrics["distribution"]
    assert check["days"] >= 10 and check["series"] == len(trained["panel"].items)


@pytest.mark.parametrize("distribution", ["negbin", "negbin-constant", "poisson"])
def test_each_distribution_s_sizes_are_served_as_named_and_survive_the_artifact(
    trained: dict[str, Any], distribution: str, tmp_path: Path
) -> None:
    model = dataclasses.replace(
        trained["model"],
        config=dataclasses.replace(trained["model"].config, distribution=distribution),
    )
    panel, known = trained["panel"], trained["known"]
    x, _, _, k, _ = cf.panel_rows(panel, known, model.info, np.array([500, 501]), 5)
    _, size = model.forecast(x, k)
    if distribution == "poisson":
        assert np.all(np.isinf(size))
    elif distribution == "negbin-constant":
        np.testing.assert_array_equal(size, np.broadcast_to(model.constant_size, size.shape))
    else:
        finite = size[np.isfinite(size)]  # a size per forecast (inf: no variance beyond Poisson)
        assert finite.size > size.size / 2 and np.unique(finite).size > 5
    loaded = count_artifact.load(count_artifact.save(model, tmp_path))
    assert loaded.config.distribution == distribution
    np.testing.assert_array_equal(loaded.forecast(x, k)[1], size)


def test_the_days_ahead_are_served_as_the_planner_chose_and_the_correlation_reported(
    trained: dict[str, Any],
) -> None:
    """``scenarios="auto"``: the chosen distribution played with the copula and with independent
    days; the better is served (an identity correlation for independent days) and the measured
    correlation of the errors is reported either way."""
    model = trained["model"]
    days = model.metrics["distribution_check"]["scenarios"]
    assert set(days["rewards"]) == {"copula", "independent"}
    assert days["chosen"] == max(days["rewards"], key=days["rewards"].get)
    assert model.config.scenarios == days["chosen"] == model.metrics["scenarios"]
    measured = np.array(model.metrics["error_correlation"])
    assert measured.shape == (5, 5) and np.allclose(np.diag(measured), 1.0)
    expected = measured if days["chosen"] == "copula" else np.eye(5)
    np.testing.assert_allclose(model.correlation, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scenarios", ["copula", "independent"])
def test_each_days_ahead_choice_survives_the_artifact_with_its_measured_correlation(
    trained: dict[str, Any], scenarios: str, tmp_path: Path
) -> None:
    """Both branches, forced: the artifact serves the measured correlation (copula) or the
    identity (independent days), says which, and keeps the measured one in its metrics."""
    model = trained["model"]
    measured = np.array(model.metrics["error_correlation"])
    served = dataclasses.replace(
        model,
        config=dataclasses.replace(model.config, scenarios=scenarios),
        correlation=measured if scenarios == "copula" else np.eye(5),
    )
    loaded = count_artifact.load(count_artifact.save(served, tmp_path))
    assert loaded.config.scenarios == scenarios
    np.testing.assert_array_equal(loaded.correlation, served.correlation)
    np.testing.assert_array_equal(np.array(loaded.metrics["error_correlation"]), measured)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"scenarios": "bogus"}, "scenarios 'bogus'"),
        ({"distribution": "gauss"}, "distribution 'gauss'"),
        ({"correlation": np.full((5, 5), 2.0)}, "unit diagonal"),
        ({"correlation": np.ones((5, 5))}, "not positive definite"),
        ({"correlation": np.eye(4)}, r"finite \(5, 5\)"),
        ({"scenarios": "independent", "correlation": np.eye(5) * 0.5 + 0.5}, "identity"),
    ],
)
def test_a_tampered_or_broken_artifact_is_refused_on_load(
    trained: dict[str, Any], change: dict[str, Any], message: str
) -> None:
    model = trained["model"]
    config = dataclasses.replace(
        model.config, **{k: v for k, v in change.items() if k != "correlation"}
    )
    broken = dataclasses.replace(model, correlation=change.get("correlation", model.correlation))
    if "correlation" not in change and config.scenarios == "independent":
        broken = dataclasses.replace(broken, correlation=np.eye(5))
    with pytest.raises(ModelInputError, match=message):
        count_artifact.from_bytes(count_artifact.to_bytes(broken), config)


def test_an_artifact_from_before_the_choice_serves_the_negative_binomial() -> None:
    assert cf.config_from({"horizon": 5}).distribution == "negbin"
    assert cf.config_from({"horizon": 5}).scenarios == "copula"  # before the days' choice
    assert cf.config_from({"distribution": "poisson"}).distribution == "poisson"
    assert cf.config_from({}).choice_optimizer == "random_shooting"


def test_an_unknown_distribution_is_refused_before_training(trained: dict[str, Any]) -> None:
    with pytest.raises(ModelInputError, match="distribution must be auto or one of"):
        cf.train_count_forecaster(
            trained["panel"], trained["known"], cf.CountModelConfig(distribution="gauss"), CALENDAR
        )
    with pytest.raises(ModelInputError, match="scenarios must be auto or one of"):
        cf.train_count_forecaster(
            trained["panel"], trained["known"], cf.CountModelConfig(scenarios="linked"), CALENDAR
        )
    with pytest.raises(ModelInputError, match="optimizer must be one of"):
        config = cf.CountModelConfig(choice_optimizer="annealing")
        cf.train_count_forecaster(trained["panel"], trained["known"], config, CALENDAR)


def test_the_choice_plays_each_held_out_day_s_own_demand(trained: dict[str, Any]) -> None:
    """``by_day_and_series`` on the rows' layout: day-ahead 0 of held-out day d and kept
    series s is the panel's demand of that series on that day."""
    model, panel, known = trained["model"], trained["panel"], trained["known"]
    days = np.arange(400, 420)
    _, y, t, k, _ = cf.panel_rows(panel, known, model.info, days, 5)
    target = (y * model.info.scale[k]).reshape(-1, 5)
    day_of = t.reshape(-1, 5)[:, 0]
    rows = day_of >= 410
    keep = np.array([1, 4, 7])
    held = by_day_and_series(target, rows, len(panel.items), keep)
    assert held.shape == (10, 3, 5)
    np.testing.assert_allclose(held[..., 0], panel.demand[410:420][:, keep], rtol=1e-12)
    np.testing.assert_allclose(held[:, :, 1], panel.demand[411:421][:, keep], rtol=1e-12)


def test_an_artifact_without_constant_sizes_loads_and_forecasts_as_before(
    trained: dict[str, Any], tmp_path: Path
) -> None:
    old = dataclasses.replace(
        trained["model"],
        config=dataclasses.replace(trained["model"].config, distribution="negbin"),
        constant_size=None,
    )
    loaded = count_artifact.load(count_artifact.save(old, tmp_path))
    assert loaded.constant_size is None and loaded.config.distribution == "negbin"
    x, _, _, k, _ = cf.panel_rows(trained["panel"], trained["known"], old.info, np.array([500]), 5)
    np.testing.assert_array_equal(loaded.forecast(x, k)[1], old.forecast(x, k)[1])
    broken = dataclasses.replace(
        old, config=dataclasses.replace(old.config, distribution="negbin-constant")
    )
    with pytest.raises(ModelInputError, match="constant sizes"):
        broken.forecast(x, k)
