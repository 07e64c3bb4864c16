"""A demand model trained per store and item (``caldec inventory train --by store``): /order
forecasts the named store's own series (issue 14)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient

from caldec.models.datasets.favorita import SalesPanel, load_favorita
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.demand_model import DemandModelConfig
from caldec.models.inventory.features import n_features
from caldec.models.inventory.forecaster import load, save, train_forecaster
from caldec.service.app import create_app
from tests.service.conftest import make_settings


@pytest.fixture(scope="module")
def by_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SalesPanel, SalesPanel]:
    data = tmp_path_factory.mktemp("favorita")
    write(SynthConfig(n_items=2, n_stores=3, start="2013-06-01", end="2016-08-31", seed=8), data)
    panel = load_favorita(data, n_items=2, by_store=True)
    summed = load_favorita(data, n_items=2)
    forecaster = train_forecaster(
        panel, DemandModelConfig(n_features=n_features(), epochs=3, mc_samples=20)
    )
    return save(forecaster, tmp_path_factory.mktemp("artifacts")), panel, summed


def test_a_panel_by_store_adds_up_to_the_panel_by_item(by_store) -> None:
    _, panel, summed = by_store
    assert (
        panel.stores == [1, 2, 3, 1, 2, 3]
        and panel.items == [summed.items[0]] * 3 + [summed.items[1]] * 3
    )
    np.testing.assert_allclose(panel.demand.reshape(-1, 2, 3).sum(axis=2), summed.demand)


def test_the_artifact_keeps_its_stores(by_store) -> None:
    artifact, panel, _ = by_store
    restored = load(artifact)
    assert restored.stores == panel.stores and restored.metrics["by"] == "store"
    assert restored.series_index()[("2", str(panel.items[0]))] == 1


@pytest.fixture
def shop(migrated_url: str, by_store) -> Iterator[TestClient]:
    settings = make_settings(
        migrated_url, inventory_model=by_store[0], inventory_candidates=300, inventory_samples=40
    )
    with TestClient(create_app(settings)) as client:
        yield client


def _order(panel: SalesPanel, series: int, store: str | None, **extra) -> dict:
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    body = {
        "item": str(panel.items[series]),
        "date": str(panel.dates[day].date()),
        "inventory": [0, 0, 0],
        "history": panel.demand[day - 40 : day, series].tolist(),
        "planner": "heuristic",
        **extra,
    }
    return body if store is None else {**body, "store": store}


def test_each_store_is_forecast_from_its_own_series(shop: TestClient, by_store) -> None:
    _, panel, _ = by_store
    means = {}
    for series, store in enumerate(panel.stores[:3]):
        out = shop.post("/order", json=_order(panel, series, str(store)))
        assert out.status_code == 200, out.text
        assert out.json()["fallback"] is None and out.json()["model_version"] == 1
        means[store] = float(np.mean(out.json()["expected"]["demand_mean"]))
    # the stores differ in size: each forecast follows its own store's recent sales
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    recent = {
        s: float(panel.demand[day - 28 : day, k].mean()) for k, s in enumerate(panel.stores[:3])
    }
    by_forecast = sorted(means, key=means.get)
    assert by_forecast == sorted(recent, key=recent.get)
    # the same store and history through the batch endpoint is the same series
    batch = shop.post(
        "/orders",
        json={"date": _order(panel, 0, None)["date"], "store": "1", "planner": "heuristic",
              "items": [{k: v for k, v in _order(panel, 0, None).items()
                         if k in ("item", "inventory", "history")}]},
    )  # fmt: skip
    assert batch.status_code == 200 and batch.json()["orders"][0]["fallback"] is None


def test_a_model_by_store_needs_the_store_and_falls_back_for_an_unknown_one(
    shop: TestClient, by_store
) -> None:
    _, panel, _ = by_store
    out = shop.post("/order", json=_order(panel, 0, None))
    assert out.status_code == 422 and "name the store" in out.json()["detail"]
    other = shop.post("/order", json=_order(panel, 0, "77"))
    assert other.status_code == 200 and "in store '77'" in other.json()["fallback"]
