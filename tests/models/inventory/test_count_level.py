"""The level correction's factor on cases whose answer is known: a forecast a known factor too
high, an unbiased one, the prior's pull, unknown days, hostile magnitudes."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.errors import ModelInputError
from caldec.models.inventory.count_level import FACTOR_RANGE, level_check, level_factors


def _poisson(mean: float, days: int, series: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).poisson(mean, size=(days, series)).astype(float)


def test_a_forecast_thirty_percent_high_gets_a_factor_of_one_over_one_point_three() -> None:
    demand = _poisson(50.0, 400, 3)
    forecasts = np.full(demand.shape, 65.0)
    factor = level_factors(forecasts, demand, np.array([400]), window=400, prior_days=0.0)
    np.testing.assert_allclose(factor, 1 / 1.3, rtol=0.025)  # the sums' sd: 0.7%


def test_an_unbiased_forecast_keeps_a_factor_near_one() -> None:
    demand = _poisson(20.0, 200, 4, seed=1)
    factor = level_factors(np.full(demand.shape, 20.0), demand, np.arange(28, 201), 28, 7.0)
    assert np.all(np.abs(factor - 1.0) < 0.12)  # 28 Poisson(20) days: sd of the ratio ~0.034
    assert abs(factor.mean() - 1.0) < 0.01


def test_the_prior_pulls_a_short_window_towards_one() -> None:
    forecasts, demand = np.full((28, 1), 10.0), np.full((28, 1), 5.0)
    none = level_factors(forecasts, demand, np.array([28]), 28, 0.0)
    week = level_factors(forecasts, demand, np.array([28]), 28, 7.0)
    assert none[0, 0] == pytest.approx(0.5)
    assert week[0, 0] == pytest.approx((140 + 70) / (280 + 70))  # 0.6: between 0.5 and 1


def test_each_end_reads_only_the_window_before_it() -> None:
    forecasts = np.full((20, 1), 10.0)
    demand = np.vstack([np.full((10, 1), 10.0), np.full((10, 1), 20.0)])
    factor = level_factors(forecasts, demand, np.array([10, 15, 20]), 5, 0.0).ravel()
    np.testing.assert_allclose(factor, [1.0, 2.0, 2.0])


def test_unknown_days_are_left_out_and_no_known_day_gives_one() -> None:
    forecasts = np.full((6, 2), 10.0)
    demand = np.array([[np.nan, 5.0]] * 3 + [[20.0, np.nan]] * 3)
    factor = level_factors(forecasts, demand, np.array([0, 3, 6]), 6, 0.0)
    np.testing.assert_allclose(factor, [[1.0, 1.0], [1.0, 0.5], [2.0, 0.5]])


def test_extreme_magnitudes_give_a_finite_factor_inside_its_range() -> None:
    forecasts = np.array([[1e308], [1e308], [1e-300]])
    demand = np.array([[1e308], [1e308], [1e308]])
    factor = level_factors(forecasts, demand, np.array([2, 3]), 3, 7.0)
    assert np.all(np.isfinite(factor))
    assert np.all((factor >= FACTOR_RANGE[0]) & (factor <= FACTOR_RANGE[1]))
    zero = level_factors(np.full((4, 1), 3.0), np.zeros((4, 1)), np.array([4]), 4, 0.0)
    assert zero[0, 0] == FACTOR_RANGE[0]  # no sales at all: the smallest factor, not 0


def test_a_window_is_summed_on_its_own_whatever_came_before() -> None:
    """A huge day earlier in the rows does not reach a later window (no running sum), and the
    same window gives the same bits wherever the rows start."""
    forecasts = np.vstack([np.full((1, 1), 1e308), np.full((10, 1), 10.0)])
    demand = np.vstack([np.full((1, 1), 1e308), np.full((10, 1), 5.0)])
    assert level_factors(forecasts, demand, np.array([11]), 5, 0.0)[0, 0] == 0.5
    rng = np.random.default_rng(3)
    f, d = rng.uniform(1, 9, size=(60, 2)), rng.uniform(1, 9, size=(60, 2))
    whole = level_factors(f, d, np.array([60]), 28, 7.0)
    np.testing.assert_array_equal(level_factors(f[-28:], d[-28:], np.array([28]), 28, 7.0), whole)
    one = [level_factors(f[:, [j]], d[:, [j]], np.array([60]), 28, 7.0)[0, 0] for j in (0, 1)]
    assert one == whole[0].tolist()


def test_a_day_without_a_forecast_is_left_out() -> None:
    forecasts = np.array([[np.nan], [10.0], [10.0]])
    demand = np.array([[100.0], [5.0], [5.0]])
    assert level_factors(forecasts, demand, np.array([3]), 3, 0.0)[0, 0] == 0.5


@pytest.mark.parametrize(
    ("forecasts", "demand", "ends", "window", "prior"),
    [
        (np.ones((3, 2)), np.ones((3, 1)), [3], 3, 0.0),
        (np.ones(3), np.ones(3), [3], 3, 0.0),
        (np.ones((3, 1)), np.ones((3, 1)), [4], 3, 0.0),
        (np.ones((3, 1)), np.ones((3, 1)), [3], 0, 0.0),
        (np.ones((3, 1)), np.ones((3, 1)), [3], 3, float("nan")),
    ],
)
def test_bad_shapes_windows_and_priors_are_refused(
    forecasts: np.ndarray, demand: np.ndarray, ends: list[int], window: int, prior: float
) -> None:
    with pytest.raises(ModelInputError):
        level_factors(forecasts, demand, np.array(ends), window, prior)


def test_the_check_serves_a_correction_of_biased_forecasts_and_not_of_noise() -> None:
    rng = np.random.default_rng(4)
    target = rng.poisson(10.0, size=(400, 5)).astype(float)
    days = np.repeat(np.arange(100), 4)
    high = np.full(target.shape, 13.0)
    fixed = level_check(high, high / 1.3, target, days, 0.25)
    assert fixed["served"] and fixed["mae_with"] < fixed["mae_without"]
    right = np.full(target.shape, 10.0)
    noisy = right * rng.uniform(0.8, 1.2, size=(400, 1))
    assert not level_check(right, noisy, target, days, 0.25)["served"]
    target[-1, 0] = np.nan  # an unknown demand (here a newest day) is left out, not an error
    assert np.isfinite(level_check(high, high / 1.3, target, days, 0.25)["mae_with"])
