"""POST /orders (every item of a store-day at once), POST /orders/evaluate (what-if) and the
replenishment parameters (issue 14)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from caldec.models.datasets.favorita import SalesPanel
from caldec.service.inventory.tables import OrderRow
from tests.service.conftest import count_rows


def _day(panel: SalesPanel) -> int:
    return int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])


def _item(panel: SalesPanel, k: int, day: int, **extra: Any) -> dict[str, Any]:
    return {
        "item": str(panel.items[k]),
        "inventory": [1, 0, 2, 0, 3],
        "history": panel.demand[day - 40 : day, k].tolist(),
        **extra,
    }


def _batch(panel: SalesPanel, **extra: Any) -> dict[str, Any]:
    day = _day(panel)
    return {
        "store": "s1",
        "date": str(panel.dates[day].date()),
        "items": [_item(panel, k, day) for k in range(4)],
        **extra,
    }


def _rows(url: str) -> list[Any]:
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(
            select(OrderRow.event_id, OrderRow.batch_id, OrderRow.planner, OrderRow.parameters,
                   OrderRow.pipeline, OrderRow.order_quantity).order_by(OrderRow.id)
        ).all()  # fmt: skip
    engine.dispose()
    return list(rows)


def test_a_batch_orders_every_item_and_logs_them_together(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    body = _batch(panel, event_id="b1")
    body["items"].append({"item": "unknown-item", "inventory": [0] * 5, "history": [4.0] * 10})
    out = shop.post("/orders", json=body)
    assert out.status_code == 200, out.text
    answer = out.json()
    assert answer["event_id"] == "b1"
    orders = answer["orders"]
    assert [o["item"] for o in orders] == [i["item"] for i in body["items"]]  # request order
    assert [o["event_id"] for o in orders] == [f"b1-{i['item']}" for i in body["items"]]
    assert [o["planner"] for o in orders] == ["calibrated"] * 4 + ["heuristic"]
    assert orders[-1]["fallback"] and orders[-1]["model_version"] is None
    assert all(o["order_quantity"] >= 0 and o["parameters"]["lead_time"] == 1 for o in orders)
    rows = _rows(migrated_url)
    assert [(r.event_id, r.batch_id) for r in rows] == [(o["event_id"], "b1") for o in orders]
    assert [r.order_quantity for r in rows] == [o["order_quantity"] for o in orders]
    # each logged order takes its outcome as a single /order's does
    sale = shop.post("/webhooks/sales", json={"event_id": orders[0]["event_id"], "demand": 3.0})
    assert sale.status_code == 200 and sale.json()["status"] == "recorded"


def test_a_batch_is_reproduced_by_its_event_id(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    first = shop.post("/orders", json=_batch(panel, event_id="r1")).json()["orders"]
    evaluated = shop.post("/orders/evaluate", json=_batch(panel, event_id="r1")).json()
    # the what-if of the planner's own order replays the plan: same forecast, same draws
    assert [e["quantity"] for e in evaluated["evaluations"]] == [o["order_quantity"] for o in first]


def test_a_batch_with_a_taken_event_id_writes_nothing(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    assert shop.post("/orders", json=_batch(panel, event_id="t1")).status_code == 200
    before = count_rows(migrated_url, OrderRow)
    again = _batch(panel, event_id="t2")
    again["items"][2]["event_id"] = f"t1-{panel.items[2]}"  # taken by the first batch
    out = shop.post("/orders", json=again)
    assert out.status_code == 409 and f"t1-{panel.items[2]}" in out.json()["detail"]
    assert count_rows(migrated_url, OrderRow) == before  # not the three free ones either


def _bad_batches(panel: SalesPanel) -> list[tuple[str, dict[str, Any]]]:
    good = _batch(panel)
    twice = {**good, "items": [good["items"][0], good["items"][0]]}
    short = {**good, "items": [{**good["items"][0], "inventory": [0, 0]}]}
    pipeline = {**good, "parameters": {"lead_time": 3}}  # no pipeline sent: 2 orders missing
    lead = {**good, "parameters": {"lead_time": 5},
            "items": [{**i, "pipeline": [0, 0, 0, 0]} for i in good["items"]]}  # fmt: skip
    huge_cost = {**good, "parameters": {"stockout_cost": 1e308}}
    nul = {**good, "items": [{**good["items"][0], "item": "a\x00b"}]}
    return [
        ("an item twice", twice),
        ("a shelf of the wrong length", short),
        ("a missing pipeline", pipeline),
        ("a lead time as long as the horizon", lead),
        ("no items", {**good, "items": []}),
        ("too many items", {**good, "items": [{**good["items"][0], "item": f"i{k}"}
                                              for k in range(1001)]}),
        ("too much work", {**good, "parameters": {"shelf_life": 60}, "items": [
            {**good["items"][0], "item": f"i{k}", "inventory": [0] * 60} for k in range(101)]}),
        ("a default event id over 128 characters", {**good, "event_id": "e" * 100,
            "items": [{**good["items"][0], "item": "x" * 40}]}),
        ("a negative minimum order", {**good, "parameters": {"min_order": -1}}),
        ("no unit cost", {**good, "parameters": {"waste_cost": 0.0, "stockout_cost": 0.0}}),
        ("a case pack of 0", {**good, "parameters": {"case_pack": 0}}),
        ("a unit cost of 1e308", huge_cost),
        ("an unknown rule", {**good, "parameters": {"holding_cost": 1.0}}),
        ("an unknown issuing", {**good, "parameters": {"issuing": "lifo"}}),
        ("a NUL in an item", nul),
        ("a quantity on /orders", {**good, "items": [{**good["items"][0], "quantity": 3}]}),
        ("two items with one event id", {**good, "items": [
            {**good["items"][0], "event_id": "same"}, {**good["items"][1], "event_id": "same"}]}),
    ]  # fmt: skip


def test_bad_batches_are_4xx_and_write_nothing(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    before = count_rows(migrated_url, OrderRow)
    for what, body in _bad_batches(panel):
        for path in ("/orders", "/orders/evaluate"):
            if what == "a quantity on /orders" and path == "/orders/evaluate":
                continue  # a what-if takes quantities
            out = shop.post(path, json=body)
            assert 400 <= out.status_code < 500, (what, path, out.text)
            assert set(out.json()) == {"type", "detail"}, (what, out.text)
    # the single /order refuses the same way
    good = _batch(panel)
    one = {**good["items"][0], "date": good["date"]}
    for bad in ({**one, "parameters": {"lead_time": 2}},  # its pipeline is missing
                {**one, "parameters": {"case_pack": 10**7}},
                {**one, "pipeline": [1.0] * 31}, {**one, "inventory": [1e308] * 5}):  # fmt: skip
        out = shop.post("/order", json=bad)
        assert out.status_code == 422 and set(out.json()) == {"type", "detail"}, out.text
    assert count_rows(migrated_url, OrderRow) == before


def test_extreme_but_valid_requests_are_answered_not_5xx(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    body = _batch(panel, event_id="x1", parameters={"case_pack": 10**6, "min_order": 10**9})
    body["items"].append({"item": "unknown", "inventory": [1e9] * 5, "history": [1e9] * 7})
    for path in ("/orders/evaluate", "/orders"):
        out = shop.post(path, json=body)
        assert out.status_code == 200, (path, out.text)


def test_a_what_if_quantity_is_made_feasible(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    body = _batch(panel, parameters={"case_pack": 6, "min_order": 20})
    body["items"] = [{**body["items"][0], "quantity": 7}]
    e = shop.post("/orders/evaluate", json=body).json()["evaluations"][0]
    assert (e["requested_quantity"], e["quantity"]) == (7, 24)


def test_the_replenishment_parameters_shape_the_orders_and_are_logged(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    rules = {"lead_time": 2, "case_pack": 6, "min_order": 12, "issuing": "fifo",
             "waste_cost": 0.5, "stockout_cost": 4.0}  # fmt: skip
    body = _batch(panel, event_id="p1", parameters=rules)
    body["items"] = [{**i, "pipeline": [6.0]} for i in body["items"]]
    body["items"][3]["parameters"] = {"case_pack": 1, "min_order": 0}  # an item's own rules
    for planner in ("calibrated", "heuristic"):
        out = shop.post("/orders", json={**body, "planner": planner, "event_id": f"p-{planner}"})
        assert out.status_code == 200, out.text
        orders = out.json()["orders"]
        for o in orders[:3]:
            q = o["order_quantity"]
            assert q == 0 or (q % 6 == 0 and q >= 12), (planner, q)
            assert o["parameters"] == {**rules, "shelf_life": 5}
        assert orders[3]["parameters"]["case_pack"] == 1
        assert orders[3]["parameters"]["lead_time"] == 2  # the request's, not overridden
    logged = [r for r in _rows(migrated_url) if r.batch_id == "p-calibrated"]
    assert all(r.pipeline == [6.0] and r.parameters["issuing"] == "fifo" for r in logged)
    # FIFO is how the day's unreported waste is derived: the oldest units sell first
    sale = shop.post("/webhooks/sales", json={"event_id": logged[0].event_id, "demand": 1.0})
    assert sale.json()["waste"] == 0.0  # the one unit expiring today was sold
    sale = shop.post("/webhooks/sales", json={"event_id": logged[1].event_id, "demand": 9.0})
    kpis = shop.get("/inventory/kpis", params={"event_prefix": "p-calibrated"}).json()
    (row,) = kpis
    assert row["cost"] == pytest.approx(0.5 * row["wasted"] + 4.0 * row["stockouts"])
    assert row["stockouts"] > 0  # 9 wanted, 6 on the shelf: the cost weighs them
    # a single /order takes the same parameters
    single = shop.post("/order", json={**body["items"][0], "date": body["date"],
                                       "parameters": rules, "event_id": "p-one"})  # fmt: skip
    assert single.status_code == 200, single.text
    assert single.json()["order_quantity"] % 6 == 0


def test_a_dearer_stockout_orders_more(shop: TestClient, artifact: tuple[Path, SalesPanel]) -> None:
    panel = artifact[1]
    totals = []
    for cost in (1.0, 25.0):
        body = _batch(panel, event_id=f"c{cost}", parameters={"stockout_cost": cost})
        out = shop.post("/orders/evaluate", json=body)
        assert out.status_code == 200, out.text
        totals.append(sum(e["quantity"] for e in out.json()["evaluations"]))
    assert totals[1] > totals[0]


def test_evaluate_logs_nothing_and_orders_more_to_stock_out_less(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    before = count_rows(migrated_url, OrderRow)
    body = _batch(panel, event_id="w1")
    body["items"] = [{**body["items"][0], "quantity": 0}, body["items"][1]]
    lo = shop.post("/orders/evaluate", json=body)
    body["items"][0] = {**body["items"][0], "quantity": 40}
    hi = shop.post("/orders/evaluate", json=body)
    assert lo.status_code == hi.status_code == 200, lo.text
    low, high = lo.json()["evaluations"][0], hi.json()["evaluations"][0]
    assert lo.json()["logged"] is False
    assert (low["quantity"], high["quantity"]) == (0, 40)
    assert sum(high["expected_stockouts"]) < sum(low["expected_stockouts"])
    assert sum(high["expected_waste"]) >= sum(low["expected_waste"])
    for e in (low, high, lo.json()["evaluations"][1]):
        c = e["cost"]
        assert 0 <= c["p5"] <= c["p50"] <= c["p95"] and c["std"] >= 0
        assert len(e["sequence"]) == len(e["expected_waste"]) == 5
    assert lo.json()["evaluations"][1]["planner"] == "calibrated"  # no quantity: the planner's
    assert count_rows(migrated_url, OrderRow) == before


@pytest.mark.parametrize("planner", ["uncalibrated", "heuristic"])
def test_every_planner_answers_a_batch(
    shop: TestClient, artifact: tuple[Path, SalesPanel], planner: str
) -> None:
    out = shop.post("/orders", json=_batch(artifact[1], planner=planner))
    assert out.status_code == 200, out.text
    assert {o["planner"] for o in out.json()["orders"]} == {planner}


def test_concurrent_batches_are_all_planned_and_reproducible(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    """The compiled planner must not be entered by two threads at once (numba's default
    threading layer aborts the process), and the forecast's seeded dropout must not interleave
    between threads: the same what-if asked six times at once answers six times the same."""
    from concurrent.futures import ThreadPoolExecutor

    panel = artifact[1]
    with ThreadPoolExecutor(max_workers=6) as pool:
        answers = list(
            pool.map(lambda k: shop.post("/orders", json=_batch(panel, event_id=f"cc{k}")),
                     range(12))
        )  # fmt: skip
        same = list(
            pool.map(lambda _: shop.post("/orders/evaluate", json=_batch(panel, event_id="cc")),
                     range(6))
        )  # fmt: skip
    assert [a.status_code for a in answers] == [200] * 12
    assert all(a.json() == same[0].json() for a in same)


@pytest.mark.postgres
def test_a_vanished_database_is_a_503_for_batches_and_they_go_through_after(
    postgres_server: str, postgres_url: str, artifact: tuple[Path, SalesPanel]
) -> None:
    from sqlalchemy import make_url

    from caldec.service.app import create_app
    from caldec.service.migrate import upgrade
    from tests.service.conftest import make_settings
    from tests.service.test_database_outage import _set_connections

    upgrade(postgres_url)
    name = make_url(postgres_url).database
    assert name
    settings = make_settings(postgres_url, inventory_model=artifact[0], inventory_shelf_life=5,
                             inventory_candidates=300, inventory_samples=40)  # fmt: skip
    body = _batch(artifact[1], event_id="outage")
    with TestClient(create_app(settings)) as client:
        _set_connections(postgres_server, name, allowed=False)
        try:
            for path in ("/orders", "/orders/evaluate"):
                down = client.post(
                    path,
                    json={
                        **body,
                        "items": [
                            {k: v for k, v in i.items() if k != "history"} for i in body["items"]
                        ],
                    },
                )
                # without history the server must read its log: the database is gone
                assert down.status_code == 503, (path, down.text)
            down = client.post("/orders", json=body)  # the forecast is fine, the commit is not
            assert down.status_code == 503, down.text
        finally:
            _set_connections(postgres_server, name, allowed=True)
        again = client.post("/orders", json=body)  # the retried batch goes through, once
        assert again.status_code == 200, again.text
    assert count_rows(postgres_url, OrderRow) == len(body["items"])
