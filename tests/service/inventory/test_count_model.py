"""A count-gbm demand model (``caldec inventory train --recipe count-gbm``) served by /order and
/orders: promotions sent for the horizon move the forecast, the forecast is a negative binomial,
and the refit follows the outcomes the server is sent."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select

from caldec.models.datasets.favorita import PAPER, SalesPanel, load_panel
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.datasets.known_ahead import load_known_ahead
from caldec.models.inventory import count_artifact
from caldec.models.inventory.count_forecaster import CountModelConfig, train_count_forecaster
from caldec.service.app import create_app
from caldec.service.inventory.tables import OrderRow
from tests.service.conftest import make_settings
from tests.service.inventory.conftest import shop_settings


@pytest.fixture(scope="module")
def count_artifact_path(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SalesPanel]:
    data = tmp_path_factory.mktemp("favorita")
    write(SynthConfig(n_items=3, n_stores=2, start="2013-06-01", end="2016-08-31", seed=5), data)
    panel = load_panel(data, n_items=3, by_store=True)
    known = load_known_ahead(data, panel)
    model = train_count_forecaster(panel, known, CountModelConfig(n_trees=60), PAPER)
    # the level correction on whatever its guard chose on these unbiased files (its test reads it)
    model = dataclasses.replace(model, config=dataclasses.replace(model.config, level_window=28))
    return count_artifact.save(model, tmp_path_factory.mktemp("artifacts")), panel


@pytest.fixture
def shop(migrated_url: str, count_artifact_path: tuple[Path, SalesPanel]) -> Iterator[TestClient]:
    settings = shop_settings(migrated_url, count_artifact_path[0])
    with TestClient(create_app(settings)) as client:
        yield client


def _batch(
    panel: SalesPanel,
    day: str,
    store: int,
    tag: str = "",
    days: int = 28,
    newest: float = 1.0,
    **item_extra: Any,
) -> dict[str, Any]:
    """``days`` of history, the newest 28 of them scaled by ``newest``."""
    at = int(np.flatnonzero(panel.dates == pd.Timestamp(day))[0])
    scale = np.r_[np.ones(days - 28), np.full(28, newest)]
    series = [k for k, s in enumerate(panel.stores or []) if s == store]
    return {
        "date": day,
        "store": str(store),
        "event_id": f"b-{store}-{day}{tag}",
        "items": [
            {
                "item": str(panel.items[k]),
                "inventory": [0, 0, 0],
                "history": np.round(panel.demand[at - days : at, k] * scale).tolist(),
                **item_extra,
            }
            for k in series
        ],
    }


def test_orders_from_a_count_model_follow_the_promotions_sent(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    panel = count_artifact_path[1]
    plain = shop.post("/orders", json=_batch(panel, "2016-06-10", 1, promotion=[0.0] * 5))
    assert plain.status_code == 200, plain.text
    promoted = shop.post("/orders", json=_batch(panel, "2016-06-10", 1, "p", promotion=[1.0] * 5))
    assert promoted.status_code == 200, promoted.text
    for a, b in zip(plain.json()["orders"], promoted.json()["orders"], strict=True):
        assert a["model_version"] == 1 and a["planner"] == "calibrated"
        assert "demand_size" in a["expected"]
        assert np.mean(b["expected"]["demand_mean"]) > 1.1 * np.mean(a["expected"]["demand_mean"])
    quantities = [sum(o["order_quantity"] for o in r.json()["orders"]) for r in (plain, promoted)]
    assert quantities[1] > quantities[0]  # a promotion sent ahead is ordered for


def test_a_history_of_56_days_lets_the_server_correct_a_level_that_fell(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    """The level correction compares the newest 28 days' sales with the day-0 forecasts made
    of them from the 28 days before each: where demand kept to the model's forecasts it changes
    little; where the newest 28 days sold half, it lowers the forecast beyond what the lags
    alone do (with 28 days sent it has nothing to read, with 40 it reads 12)."""
    panel = count_artifact_path[1]

    def mean(**kw: Any) -> float:
        out = shop.post("/orders", json=_batch(panel, "2016-06-14", 2, **kw))
        assert out.status_code == 200, out.text
        return float(np.mean([o["expected"]["demand_mean"] for o in out.json()["orders"]]))

    short, long = mean(tag="s"), mean(tag="l", days=56)
    assert abs(long / short - 1) < 0.15
    fell_short, fell_long = mean(tag="fs", newest=0.5), mean(tag="fl", days=56, newest=0.5)
    assert fell_short < short  # the lags see the fall
    assert fell_long < 0.9 * fell_short  # and the correction sees the forecasts run high
    fell_partly = mean(tag="fp", days=40, newest=0.5)  # 12 days to read, padded by the server
    assert fell_partly < 0.97 * fell_short


def test_a_price_history_with_unknown_days_is_accepted(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    history = [None] * 30 + [2.5] * 26  # null: no price known that day
    out = shop.post(
        "/orders",
        json=_batch(count_artifact_path[1], "2016-06-16", 1, days=56, price_history=history),
    )
    assert out.status_code == 200, out.text
    assert all(o["order_quantity"] >= 0 for o in out.json()["orders"])


def test_a_count_model_plans_with_the_combined_search_and_the_policy_search_logs_its_rules(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    assert shop.app.state.inventory.planner_config.optimizer == "combined"  # type: ignore[attr-defined]
    panel = count_artifact_path[1]
    settings = make_settings(
        migrated_url, inventory_model=count_artifact_path[0], inventory_optimizer="policy"
    )
    with TestClient(create_app(settings)) as policy:
        assert policy.app.state.inventory.planner_config.optimizer == "policy"  # type: ignore[attr-defined]
        out = policy.post("/orders", json=_batch(panel, "2016-06-12", 1))
        assert out.status_code == 200, out.text
        for order in out.json()["orders"]:
            sequence = order["expected"]["sequence"]
            assert len(sequence) == 5 and sequence[0] == order["order_quantity"]
        what_if = policy.post("/orders/evaluate", json=_batch(panel, "2016-06-12", 1, "w"))
        assert what_if.status_code == 200, what_if.text


def test_the_uncalibrated_planner_gets_the_models_own_poisson(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    panel = count_artifact_path[1]
    body = {**_batch(panel, "2016-06-11", 2), "planner": "uncalibrated"}
    out = shop.post("/orders", json=body)
    assert out.status_code == 200, out.text
    for order in out.json()["orders"]:
        mean, std = np.array(order["expected"]["demand_mean"]), order["expected"]["demand_std"]
        np.testing.assert_allclose(std, np.sqrt(mean), rtol=1e-9)
        assert order["expected"]["demand_size"] == [None] * 5  # the Poisson planned on
    what_if = shop.post("/orders/evaluate", json=_batch(panel, "2016-06-11", 2, "w"))
    assert what_if.status_code == 200, what_if.text


@pytest.mark.parametrize(
    ("extra", "message"),
    [({"promotion": [0.0] * 4}, "promotion must list the 5 days ahead"),
     ({"promotion": [1.5] * 5}, "less than or equal to 1"),
     ({"price": [0.0] * 5}, "greater than 0"),
     ({"price_history": [2.0, 0.0]}, "greater than 0"),
     ({"price_history": [1e308]}, "less than or equal to 1000000000"),
     ({"price_history": ["2.0\u0000"]}, "valid number"),
     ({"price_history": [None] * 401}, "at most 400")],
)  # fmt: skip
def test_bad_known_ahead_values_are_a_422_that_logs_nothing(
    shop: TestClient,
    migrated_url: str,
    count_artifact_path: tuple[Path, SalesPanel],
    extra: dict[str, Any],
    message: str,
) -> None:
    panel = count_artifact_path[1]
    out = shop.post("/orders", json=_batch(panel, "2016-06-12", 1, **extra))
    assert out.status_code == 422 and message in out.json()["detail"]
    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        assert conn.scalar(select(func.count()).select_from(OrderRow)) == 0
    engine.dispose()


def _order_and_report(
    shop: TestClient, panel: SalesPanel, first: str, last: str, store: int
) -> None:
    """One store's orders for each day, each answered by its day's demand on the sales webhook."""
    columns = [k for k, s in enumerate(panel.stores or []) if s == store]
    for day in pd.date_range(first, last):
        out = shop.post("/orders", json=_batch(panel, str(day.date()), store))
        assert out.status_code == 200, out.text
        at = int(np.flatnonzero(panel.dates == day)[0])
        for order, k in zip(out.json()["orders"], columns, strict=True):
            demand = float(panel.demand[at, k])
            sale = {"event_id": order["event_id"], "store": str(store), "demand": demand}
            assert shop.post("/webhooks/sales", json=sale).status_code == 200


def test_the_refit_follows_the_outcomes_it_is_sent(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    panel = count_artifact_path[1]
    _order_and_report(shop, panel, "2016-06-01", "2016-06-30", 1)
    refit = shop.post("/inventory/refit")
    assert refit.status_code == 200, refit.text
    body = refit.json()
    assert body["rule"].startswith("rolling window")
    assert len(body["per_day_ahead"]) == 5
    for day_ahead in body["per_day_ahead"]:
        assert {"raw", "serving", "candidate", "served"} <= set(day_ahead)
        assert day_ahead["n_eval"] >= 20
    served = shop.get("/healthz").json()
    if body["accepted"]:  # a new version is stored and served
        assert body["model_version"] == 2
        later = shop.post("/orders", json=_batch(panel, "2016-07-02", 1))
        assert {o["model_version"] for o in later.json()["orders"]} == {2}
    else:
        assert body["model_version"] == 1
    assert served is not None


def test_a_refit_without_enough_outcomes_is_a_409(
    shop: TestClient, count_artifact_path: tuple[Path, SalesPanel]
) -> None:
    _order_and_report(shop, count_artifact_path[1], "2016-06-01", "2016-06-07", 2)
    refit = shop.post("/inventory/refit")
    assert refit.status_code == 409 and "no refit yet" in refit.json()["detail"]
