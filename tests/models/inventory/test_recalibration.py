"""Known answers of the demand recalibrators' refit on logged orders (no database)."""

from __future__ import annotations

from datetime import date, timedelta

import numpy as np
import pytest

from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.calibration.split import in_evaluation_part
from caldec.models.inventory.recalibration import (
    SPLIT_NAME,
    LoggedOrder,
    RefitConfig,
    RefitNotPossible,
    pit_points,
    refit_recalibrators,
    split_points,
)

HORIZON = 3
START = date(2016, 1, 1)


def _orders(n_days: int, std_scale: float, seed: int = 0) -> list[LoggedOrder]:
    """One item's orders on ``n_days`` days: day ``t``'s demand is ``N(m_t, s_t^2)``, and the
    order on day ``d`` forecasts day ``d + h`` as ``N(m_{d+h}, (std_scale * s_{d+h})^2)``."""
    rng = np.random.default_rng(seed)
    days = n_days + HORIZON
    m = rng.uniform(5.0, 20.0, days)
    s = rng.uniform(1.0, 4.0, days)
    y = rng.normal(m, s)
    return [
        LoggedOrder(
            event_id=f"e{d}",
            item="1",
            store=None,
            day=START + timedelta(days=d),
            mean=m[d : d + HORIZON].tolist(),
            std=(std_scale * s[d : d + HORIZON]).tolist(),
            is_calibration=True,
            demand=float(y[d]),
        )
        for d in range(n_days)
    ]


def test_forecasts_of_the_true_distribution_are_calibrated_already() -> None:
    outcome = refit_recalibrators(_orders(2000, std_scale=1.0), [None] * HORIZON)
    days = outcome.metrics["per_day_ahead"]
    assert [d["day_ahead"] for d in days] == list(range(HORIZON))
    assert all(d["raw"] < 0.03 and d["serving"] == d["raw"] for d in days)
    before = outcome.metrics["calibration_error_before"]
    after = outcome.metrics["calibration_error_after"]
    assert before < 0.03 and after < 0.03
    assert outcome.accepted or after - before < 0.02  # a candidate within noise of the identity
    assert all(isinstance(r, IsotonicRecalibrator) for r in outcome.recalibrators)


def test_too_narrow_forecasts_are_recalibrated() -> None:
    outcome = refit_recalibrators(_orders(1000, std_scale=0.2), [None] * HORIZON)
    days = outcome.metrics["per_day_ahead"]
    assert all(d["raw"] > 0.5 for d in days)  # most PITs pile up near 0 and 1
    assert all(d["candidate"] < d["raw"] / 10 for d in days)
    assert outcome.accepted and outcome.metrics["accepted"] is True
    assert outcome.metrics["calibration_error_after"] < outcome.metrics["calibration_error_before"]


def test_a_candidate_worse_than_the_serving_set_is_refused() -> None:
    orders = _orders(1000, std_scale=0.2)
    # serving recalibrators fit on the evaluation points themselves beat any fit on the rest
    serving = [IsotonicRecalibrator().fit(split_points(p, 0.25)[1]) for p in pit_points(orders, 3)]
    outcome = refit_recalibrators(orders, serving)
    metrics = outcome.metrics
    assert not outcome.accepted and metrics["accepted"] is False
    assert metrics["calibration_error_after"] > metrics["calibration_error_before"]


def test_too_few_fit_points_keep_the_serving_recalibrator() -> None:
    orders = _orders(40, std_scale=0.2)
    serving = [IsotonicRecalibrator().fit(np.linspace(0.0, 1.0, 11)), None, None]
    outcome = refit_recalibrators(orders, serving, RefitConfig(min_points=1000))
    assert outcome.recalibrators == serving  # the very objects: nothing was refit
    days = outcome.metrics["per_day_ahead"]
    assert all(d["n_fit"] < 1000 and d["candidate"] == d["serving"] for d in days)
    assert outcome.accepted  # a tie keeps the candidate, which is the serving set


def test_no_evaluation_points_is_not_possible() -> None:
    orders = [
        LoggedOrder(o.event_id, o.item, o.store, o.day, o.mean, o.std, False, o.demand)
        for o in _orders(100, std_scale=1.0)
    ]
    with pytest.raises(RefitNotPossible, match="no held-out outcomes"):
        refit_recalibrators(orders, [None] * HORIZON)


def test_points_pair_a_forecast_with_the_later_demand_of_the_same_item_and_store() -> None:
    day = START
    orders = [
        LoggedOrder("a", "1", "s1", day, [2.0, 2.0], [1.0, 1.0], True, 2.0),
        LoggedOrder("b", "1", "s1", day + timedelta(days=1), [9.0, 9.0], [1.0, 1.0], False, 3.0),
        LoggedOrder("c", "1", "s2", day + timedelta(days=1), [9.0, 9.0], [1.0, 1.0], True, 9.0),
        LoggedOrder("d", "2", "s1", day + timedelta(days=1), [9.0, 9.0], [1.0, 1.0], True, 9.0),
    ]
    points = pit_points(orders, 2)
    # day ahead 0: every calibration order with its own day's demand; "b" is not calibration
    assert [e for e, _ in points[0]] == ["a", "c", "d"]
    assert [p for _, p in points[0]] == [0.5, 0.5, 0.5]
    # day ahead 1: only "a" has a later demand of its item and store ("b"'s 3.0)
    assert [e for e, _ in points[1]] == ["a"]
    assert points[1][0][1] == pytest.approx(0.8413447, abs=1e-6)


def test_the_fit_and_evaluation_parts_are_the_hashed_split() -> None:
    points = [(f"e{k}", k / 100) for k in range(100)]
    fit, ev = split_points(points, 0.25)
    chosen = [p for e, p in points if in_evaluation_part(SPLIT_NAME, e, 0.25)]
    assert ev.tolist() == chosen and fit.size + ev.size == 100
