"""POST /order, POST /webhooks/sales, KPIs and the demand-recalibrator refit, on real databases."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from caldec.models.datasets.favorita import PAPER, SalesPanel
from caldec.service.app import create_app
from caldec.service.inventory.tables import DemandModelRow, OrderRow, SalesRow
from tests.service.conftest import count_rows, make_settings
from tests.service.inventory.conftest import shop_settings


def _body(panel: SalesPanel, item: int, day: int, **extra: Any) -> dict[str, Any]:
    return {
        "item": str(panel.items[item]),
        "date": str(panel.dates[day].date()),
        "inventory": [1, 0, 2, 0, 3],
        "history": panel.demand[day - 40 : day, item].tolist(),
        **extra,
    }


def _feed(shop: TestClient, panel: SalesPanel, days: range, prefix: str) -> None:
    """Heuristic orders for 4 items on each day, each followed by that day's demand."""
    for day in days:
        for item in range(4):
            out = shop.post(
                "/order",
                json=_body(panel, item, day, planner="heuristic", event_id=f"{prefix}{day}-{item}"),
            ).json()
            shop.post(
                "/webhooks/sales",
                json={"event_id": out["event_id"], "demand": float(panel.demand[day, item])},
            )


def test_order_without_a_demand_model_is_a_clear_409(migrated_url: str) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        response = client.post(
            "/order",
            json={"item": "1", "date": "2016-06-01", "inventory": [0] * 3, "history": [1.0] * 30},
        )
        assert response.status_code == 409 and response.json()["type"] == "no_demand_model"
        # without history too: the missing model is named, not the history
        bare = client.post("/order", json={"item": "1", "date": "2016-06-01", "inventory": [0] * 3})
    assert bare.status_code == 409 and bare.json()["type"] == "no_demand_model"


def test_the_papers_model_plans_with_the_papers_random_shooting_by_default(
    shop: TestClient,
) -> None:
    assert shop.app.state.inventory.settings.inventory_optimizer == "auto"  # type: ignore[attr-defined]
    assert shop.app.state.inventory.planner_config.optimizer == "random_shooting"  # type: ignore[attr-defined]


def test_orders_are_planned_logged_and_their_outcomes_recorded_once(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    body_of: dict[str, int] = {}
    for planner in ("calibrated", "uncalibrated", "heuristic"):
        out = shop.post(
            "/order", json=_body(panel, 0, day, planner=planner, event_id=f"o-{planner}")
        )
        assert out.status_code == 200, out.text
        body = out.json()
        assert body["order_quantity"] >= 0 and body["model_version"] == 1
        assert len(body["expected"]["demand_mean"]) == 5
        body_of[planner] = body["order_quantity"]
    assert count_rows(migrated_url, OrderRow) == 3
    first = shop.post("/webhooks/sales", json={"event_id": "o-calibrated", "demand": 4})
    assert first.status_code == 200 and first.json()["status"] == "recorded"
    # 6 units in stock, 4 sold at random across ages: 1/3 of the unit expiring today is left
    assert first.json()["sales"] == 4 and first.json()["waste"] == pytest.approx(1 / 3)
    again = shop.post("/webhooks/sales", json={"event_id": "o-calibrated", "demand": 4})
    assert again.json()["status"] == "duplicate"
    assert (
        shop.post("/webhooks/sales", json={"event_id": "o-calibrated", "demand": 5}).status_code
        == 409
    )
    assert shop.post("/webhooks/sales", json={"event_id": "nope", "demand": 5}).status_code == 404
    event = shop.get("/events/o-calibrated").json()  # the order read back, with its outcome
    assert event["kind"] == "order" and event["order_quantity"] == body_of["calibrated"]
    assert event["outcome"]["demand"] == 4 and event["outcome"]["waste"] == pytest.approx(1 / 3)
    assert shop.get("/events/o-heuristic").json()["outcome"] is None
    assert shop.post("/webhooks/sales", json={"event_id": "o-heuristic"}).status_code == 422
    assert count_rows(migrated_url, SalesRow) == 1
    kpis = shop.get("/inventory/kpis").json()
    assert len(kpis) == 1 and kpis[0]["planner"] == "calibrated" and kpis[0]["days"] == 1
    assert kpis[0]["shipped"] == _order_quantity(migrated_url, "o-calibrated")
    assert kpis[0]["wasted"] == pytest.approx(1 / 3) and kpis[0]["stockouts"] == 0.0
    assert kpis[0]["reward"] == pytest.approx(-1 / 3)
    assert shop.get("/inventory/kpis", params={"by_item": True}).json()[0]["item"] == str(
        panel.items[0]
    )


def _order_quantity(url: str, event_id: str) -> int:
    engine = create_engine(url)
    with engine.connect() as conn:
        q = int(conn.scalar(select(OrderRow.order_quantity).where(OrderRow.event_id == event_id)))
    engine.dispose()
    return q


@pytest.mark.parametrize(
    "change",
    [
        {"inventory": [1, 2]},
        {"inventory": [1, 2, 3, 4, -1]},
        {"history": [1.0] * 10},
        {"item": "no-such-item", "history": [1.0, 2.0]},  # unknown: the fallback needs 7 days
        {"planner": "psychic"},
        {"date": "2016-13-01"},
        {"inventory": [1, 2, 3, 4, float("nan")]},
    ],
)
def test_bad_orders_are_4xx_and_write_nothing(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str, change: dict[str, Any]
) -> None:
    import json

    panel = artifact[1]
    body = {**_body(panel, 1, 900), **change}
    response = shop.post(
        "/order",
        content=json.dumps(body, allow_nan=True),
        headers={"content-type": "application/json"},
    )
    assert 400 <= response.status_code < 500 and set(response.json()) == {"type", "detail"}
    assert count_rows(migrated_url, OrderRow) == 0


def test_refit_on_held_out_outcomes_lowers_their_calibration_error(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    start = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    _feed(shop, panel, range(start, start + 60), "d")
    result = shop.post("/inventory/refit")
    assert result.status_code == 200, result.text
    metrics = result.json()
    days = metrics["per_day_ahead"]
    assert len(days) == 5 and all(d["n_fit"] >= 20 for d in days)
    # "raw" is the logged Gaussian the recalibrators apply to (MC dropout, variance-scaled on
    # the training's calibration days): recalibration on logged outcomes improves on it
    raw = np.mean([d["raw"] for d in days])
    assert np.mean([d["candidate"] for d in days]) < 0.9 * raw
    if metrics["accepted"]:
        assert metrics["model_version"] == 2
        assert shop.post("/order", json=_body(panel, 0, start + 61)).json()["model_version"] == 2
        # the stored refit keeps the model's calendar: a restart still refuses training days
        engine = create_engine(shop.app.state.settings.database_url)  # type: ignore[attr-defined]
        with engine.connect() as conn:
            stored = conn.scalar(select(DemandModelRow.metrics).where(DemandModelRow.version == 2))
        engine.dispose()
        assert stored["calendar"] == asdict(PAPER)


def test_the_server_worker_refits_the_demand_model_after_n_outcomes(
    migrated_url: str, artifact: tuple[Path, SalesPanel]
) -> None:
    import time

    panel = artifact[1]
    settings = shop_settings(
        migrated_url,
        artifact[0],
        inventory_shelf_life=5,
        inventory_calibration_fraction=0.5,
        inventory_refit_every_n=150,
        scheduler_interval_seconds=0.05,
    )
    start = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    with TestClient(create_app(settings)) as shop:
        _feed(shop, panel, range(start, start + 40), "w")
        runtime = shop.app.state.inventory  # type: ignore[attr-defined]
        deadline = time.monotonic() + 20
        while runtime.outcomes_since_refit >= 150 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert runtime.outcomes_since_refit < 150  # the worker ran a refit and reset the count
