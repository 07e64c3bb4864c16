"""GET /inventory/kpis sums only what it is asked for: a date range, a store, one run's event
ids; and gives a daily series (issue 14: one manual order must not pollute a replay's totals)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient

from caldec.models.datasets.favorita import SalesPanel
from tests.service.inventory.test_api import _body


def _order(shop: TestClient, panel: SalesPanel, item: int, day: int, event: str, **extra) -> float:  # type: ignore[no-untyped-def]
    out = shop.post(
        "/order", json=_body(panel, item, day, planner="heuristic", event_id=event, **extra)
    )
    assert out.status_code == 200, out.text
    demand = float(panel.demand[day, item])
    sold = shop.post("/webhooks/sales", json={"event_id": event, "demand": demand})
    assert sold.status_code == 200, sold.text
    return float(out.json()["order_quantity"])


def test_kpis_filter_by_days_store_and_run_and_give_a_daily_series(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    first = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    shipped: dict[tuple[str, int], float] = {}
    for offset in range(3):  # a replay's run: three days, store s1
        for item in range(2):
            day = first + offset
            shipped[("run", day)] = shipped.get(("run", day), 0.0) + _order(
                shop, panel, item, day, f"run7-{offset}-{item}", store="s1"
            )
    manual = _order(shop, panel, 0, first + 1, "manual-1", store="s2")  # someone tries it by hand

    def kpis(**params: object) -> list[dict[str, object]]:
        out = shop.get("/inventory/kpis", params=params)
        assert out.status_code == 200, out.text
        return list(out.json())

    everything = kpis()
    assert everything[0]["days"] == 7
    run = kpis(event_prefix="run7-")
    assert run[0]["days"] == 6
    assert run[0]["shipped"] == pytest.approx(sum(shipped.values()))
    assert kpis(store="s2")[0]["shipped"] == pytest.approx(manual)
    assert kpis(store="s1") == run
    day2 = str(panel.dates[first + 1].date())
    assert kpis(**{"from": day2, "to": day2})[0]["days"] == 3  # two run orders and the manual one
    assert kpis(**{"from": "2001-01-01", "to": "2001-12-31"}) == []
    series = kpis(event_prefix="run7-", by_day="true")
    assert [row["day"] for row in series] == [str(panel.dates[first + k].date()) for k in range(3)]
    assert [row["shipped"] for row in series] == pytest.approx(
        [shipped[("run", first + k)] for k in range(3)]
    )
    by_item_day = kpis(event_prefix="run7-", by_day="true", by_item="true")
    assert len(by_item_day) == 6 and all(row["days"] == 1 for row in by_item_day)


@pytest.mark.parametrize(
    "params",
    [
        {"from": "2016-07-01", "to": "2016-06-01"},  # reversed range
        {"from": "2016-13-01"},  # no such month
        {"from": "1700000000"},  # not a date
        {"store": "s 1"},  # a space: not a name
        {"event_prefix": "run\x00"},  # NUL
        {"to": "x" * 11},  # too long
        {"form": "2016-06-01"},  # a typo: not an unfiltered total
    ],
)
def test_bad_kpi_queries_are_a_clear_422(shop: TestClient, params: dict[str, str]) -> None:
    out = shop.get("/inventory/kpis", params=params)
    assert out.status_code == 422, out.text
    body = out.json()
    assert set(body) == {"type", "detail"} and body["detail"]


def test_kpi_errors_name_the_parameters_and_prefixes_are_case_sensitive(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    first = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    _order(shop, panel, 0, first, "Run8-0")
    out = shop.get("/inventory/kpis", params={"from": "2016-07-01", "to": "2016-06-01"})
    assert out.status_code == 422 and "'from' must not be after 'to'" in out.json()["detail"]
    bad = shop.get("/inventory/kpis", params={"from": "June"})
    assert bad.status_code == 422 and bad.json()["detail"].startswith("from:")
    assert shop.get("/inventory/kpis", params={"event_prefix": "run8-"}).json() == []
    assert shop.get("/inventory/kpis", params={"event_prefix": "Run8-"}).json()[0]["days"] == 1
