"""The served demand forecast respects the world: never a negative mean, and a failure of the
server's own model is a logged 500 with its cause, never a 422 about the caller (issue 14)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from caldec.models.datasets.favorita import PAPER, SalesPanel
from caldec.models.inventory.planner import demand_moments
from caldec.service.inventory.history import with_logged_history
from caldec.service.inventory.schemas import OrderRequest
from caldec.service.inventory.tables import OrderRow
from tests.service.conftest import count_rows
from tests.service.inventory.test_api import _body


def test_a_slow_item_gets_a_non_negative_forecast_and_every_planner_answers(
    shop: TestClient,
    artifact: tuple[Path, SalesPanel],
) -> None:
    panel = artifact[1]
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    for planner in ("calibrated", "uncalibrated", "heuristic"):
        # forty days without a sale: the network's Gaussian may well sit below zero
        body = _body(panel, 1, day, planner=planner, history=[0.0] * 40)
        out = shop.post("/order", json=body)
        assert out.status_code == 200, out.text
        expected = out.json()["expected"]
        assert min(expected["demand_mean"]) >= 0.0 and min(expected["demand_std"]) >= 0.0
        # the moments of MC dropout's own Gaussian censored at 0; the calibrated planner is
        # given (and reports as demand_scale) the variance-scaled std its recalibrators take
        served = shop.app.state.inventory.forecaster  # type: ignore[attr-defined]
        raw_scale = np.asarray(expected["demand_scale"])
        if planner == "calibrated":
            raw_scale = raw_scale / served.variance_scale
        mean, std = demand_moments(expected["demand_loc"], raw_scale)
        np.testing.assert_allclose(expected["demand_mean"], mean)
        np.testing.assert_allclose(expected["demand_std"], std)


def test_a_broken_model_is_a_logged_500_and_writes_nothing(
    shop: TestClient,
    artifact: tuple[Path, SalesPanel],
    migrated_url: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    panel = artifact[1]
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    served = shop.app.state.inventory.forecaster  # type: ignore[attr-defined]
    with torch.no_grad():  # a model whose weights went NaN (a corrupt artifact, say)
        for weight in served.model.net_.parameters():
            weight.fill_(float("nan"))
    before = count_rows(migrated_url, OrderRow)
    with caplog.at_level(logging.ERROR, logger="caldec.inventory"):
        out = shop.post("/order", json=_body(panel, 0, day, planner="heuristic"))
    assert out.status_code == 500, out.text
    assert out.json()["type"] == "planning_failed"
    assert "the request itself is valid" in out.json()["detail"]
    assert any("failed" in r.getMessage() and "finite" in r.getMessage() for r in caplog.records)
    assert count_rows(migrated_url, OrderRow) == before


def test_an_order_for_a_day_the_model_trained_on_is_refused(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    served = shop.app.state.inventory.forecaster  # type: ignore[attr-defined]
    assert served.calendar == PAPER  # trained with the defaults, and the calendar stored
    day = int(np.flatnonzero(panel.dates == pd.Timestamp(PAPER.train_end))[0])
    out = shop.post("/order", json=_body(panel, 0, day, planner="heuristic"))
    assert out.status_code == 422, out.text
    assert "trained on days up to 2016-05-31" in out.json()["detail"]
    after = shop.post("/order", json=_body(panel, 0, day + 1, planner="heuristic"))
    assert after.status_code == 200, after.text


def test_an_unknown_item_falls_back_to_the_heuristic_and_says_so(
    shop: TestClient, artifact: tuple[Path, SalesPanel], migrated_url: str
) -> None:
    panel = artifact[1]
    day = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    history = [4.0, 6.0, 5.0, 5.0, 3.0, 7.0, 5.0, 5.0]
    body = {**_body(panel, 0, day, planner="calibrated"), "item": "999999", "history": history}
    body["inventory"] = [0, 0, 0, 0, 0]
    out = shop.post("/order", json={**body, "event_id": "fallback-1"})
    assert out.status_code == 200, out.text
    answer = out.json()
    assert answer["planner"] == "heuristic" and answer["model_version"] is None
    assert "does not know item '999999'" in answer["fallback"]
    mean = float(np.mean(history[-7:]))
    assert answer["expected"]["demand_mean"][0] == pytest.approx(mean)
    assert answer["order_quantity"] == round(1.5 * mean)  # nothing in stock
    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        logged = conn.execute(
            select(OrderRow.planner, OrderRow.is_calibration).where(
                OrderRow.event_id == "fallback-1"
            )
        ).one()
    engine.dispose()
    assert tuple(logged) == ("heuristic", False)  # never a calibration point of the model
    short = shop.post("/order", json={**body, "history": [1.0, 2.0]})
    assert short.status_code == 422 and "at least 7 days" in short.json()["detail"]


def test_an_order_without_history_uses_the_outcomes_the_server_logged(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    panel = artifact[1]
    first = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    for day in range(first, first + 30):  # a store reports 30 days of item 0
        body = {**_body(panel, 0, day, planner="heuristic"), "store": "s9"}
        out = shop.post("/order", json={**body, "event_id": f"h-{day}"})
        assert out.status_code == 200, out.text
        demand = float(panel.demand[day, 0])
        assert shop.post(
            "/webhooks/sales", json={"event_id": f"h-{day}", "demand": demand}
        ).is_success
    day = first + 30
    sent = {**_body(panel, 0, day, planner="heuristic"), "store": "s9"}
    kept = {key: value for key, value in sent.items() if key != "history"}
    factory = shop.app.state.session_factory  # type: ignore[attr-defined]
    filled = with_logged_history(factory, OrderRequest.model_validate(kept))
    assert filled.history == [float(v) for v in panel.demand[first:day, 0]]  # oldest first
    without = shop.post("/order", json=kept)
    assert without.status_code == 200, without.text
    assert min(without.json()["expected"]["demand_mean"]) >= 0.0
    # another store has reported nothing: a clear 422 that says what to send
    other = shop.post("/order", json={**kept, "store": "s10"})
    assert other.status_code == 422
    assert "only the 0 days" in other.json()["detail"] and "send history" in other.json()["detail"]


def test_a_refit_after_a_new_trained_model_uses_only_that_models_forecasts(
    shop: TestClient, artifact: tuple[Path, SalesPanel]
) -> None:
    """Another trained model's logged forecasts are of another kind (an older artifact logged
    MC dropout's raw std): they still give later days' demand, never calibration points."""
    from caldec.service.inventory.runtime import load_demand_model, register_artifact
    from tests.service.inventory.test_api import _feed

    panel = artifact[1]
    start = int(np.flatnonzero(panel.dates == pd.Timestamp("2016-06-01"))[0])
    _feed(shop, panel, range(start, start + 60), "old")
    app = shop.app  # type: ignore[attr-defined]
    assert register_artifact(app.state.session_factory, artifact[0]) == 2  # a new trained one
    load_demand_model(app.state.session_factory, app.state.inventory)
    refused = shop.post("/inventory/refit")
    assert refused.status_code == 409, refused.text  # no calibration point of version 2 yet
    _feed(shop, panel, range(start + 60, start + 90), "new")
    again = shop.post("/inventory/refit")
    assert again.status_code == 200, again.text
    fit = [d["n_fit"] + d["n_eval"] for d in again.json()["per_day_ahead"]]
    assert 0 < max(fit) < 100  # version 2's ~60 (half of 4 x 30), not all ~180
