from __future__ import annotations

import numpy as np
import pytest

from caldec.models.errors import ModelInputError
from caldec.models.inventory.perishable import simulate, step


def test_one_day_follows_the_paper_order_of_events() -> None:
    # 2 units expire today, 3 tomorrow; demand 1; an order of 4 arrives for tomorrow.
    day = step([[2, 3]], [4], [1], np.random.default_rng(0))
    assert day.sales.tolist() == [1.0] and day.stockouts.tolist() == [0.0]
    assert day.waste[0] + day.inventory[0, 0] == 4.0  # 5 - 1 sold = waste (age 1) + carried
    assert day.inventory[0, -1] == 4.0  # the order arrives with shelf life L
    assert day.reward.tolist() == [-(day.waste[0])]


def test_stockouts_are_unmet_demand_and_everything_sells_when_demand_is_high() -> None:
    day = step([[1, 2, 3]], [0], [10], np.random.default_rng(0))
    assert day.sales[0] == 6 and day.stockouts[0] == 4 and day.waste[0] == 0
    np.testing.assert_array_equal(day.inventory[0], [0, 0, 0])


def test_units_are_conserved_over_many_days() -> None:
    rng = np.random.default_rng(1)
    q = rng.integers(0, 10, size=(500, 4))
    orders = rng.integers(0, 8, size=(500, 30))
    demands = rng.poisson(6, size=(500, 30))
    final, sales, waste, stockouts = simulate(q, orders, demands, rng)
    assert np.all(final >= 0)
    units_in = q.sum(axis=1) + orders.sum(axis=1)
    np.testing.assert_array_equal(
        units_in, final.sum(axis=1) + sales.sum(axis=1) + waste.sum(axis=1)
    )
    np.testing.assert_array_equal(sales + stockouts, demands)


def test_sold_units_are_drawn_at_random_across_ages_not_fifo() -> None:
    rng = np.random.default_rng(2)
    q = np.tile([50, 50], (20_000, 1))
    day = step(q, np.zeros(20_000), np.full(20_000, 50), rng)
    # Random issuing sells half of the oldest units on average (FIFO would sell all 50 of them),
    # so about 25 of the 50 expiring units are wasted.
    assert day.waste.mean() == pytest.approx(25.0, abs=0.2)
    assert day.waste.min() > 0 and day.waste.max() < 50


def test_proportional_issuing_is_the_expectation_of_random_issuing() -> None:
    rng = np.random.default_rng(3)
    q = np.tile([4, 7, 9], (50_000, 1))
    random_day = step(q, np.zeros(50_000), np.full(50_000, 11), rng)
    expected_day = step([4, 7, 9], 0, 11, issuing="proportional")
    assert random_day.waste.mean() == pytest.approx(float(expected_day.waste), abs=0.02)
    np.testing.assert_allclose(random_day.inventory.mean(axis=0), expected_day.inventory, atol=0.03)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ModelInputError):
        step([[1, 2]], [1], [-1], np.random.default_rng(0))
    with pytest.raises(ModelInputError):
        step([[1, 2]], [1], [1])  # random issuing needs an rng
    with pytest.raises(ModelInputError):
        step([[1.5, 2]], [1], [1], np.random.default_rng(0))
    with pytest.raises(ModelInputError):
        simulate([[1, 2]], [[1, 1]], [[1, 1, 1]], np.random.default_rng(0))
