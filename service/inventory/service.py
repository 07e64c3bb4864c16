"""What the inventory endpoints do: plan an order, record a day's sales, report KPIs.

As for bandits, an order is committed before its answer and an outcome before its 200. The
serving demand model is ``service.inventory.runtime``'s; its refit is ``service.inventory.refit``.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections import defaultdict
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.calibration.split import event_seed
from models.errors import ModelInputError
from models.inventory.features import features_before
from models.inventory.forecaster import DemandForecaster
from models.inventory.perishable import step
from models.inventory.planner import demand_moments, heuristic_order, plan_order
from models.inventory.recalibration import is_calibration_order
from service.db import new_event_id, session_scope
from service.errors import Conflict, InvalidInput, NotFound, ServiceError
from service.inventory import repository
from service.inventory.runtime import InventoryRuntime
from service.inventory.schemas import (
    KpiQuery,
    KpiRow,
    OrderRequest,
    OrderResponse,
    SalesRequest,
    SalesResponse,
)

log = logging.getLogger("caldec.inventory")


def _served_model(
    runtime: InventoryRuntime, request: OrderRequest
) -> tuple[DemandForecaster, int, int | None]:
    """The serving model (409 without one), after checking that the order's day is not one it
    trained on (422), and the item's index in it (``None``: the model does not know it)."""
    forecaster, version = runtime.serving(
        "no demand model is loaded: train one with `caldec inventory train` "
        "and set CALDEC_INVENTORY_MODEL"
    )
    last = forecaster.calendar.last_training_day
    if request.date <= last:
        raise InvalidInput(
            f"the demand model was trained on days up to {last}: an order for {request.date} "
            "would be forecast from its own training data (train another model with "
            "`caldec inventory train --train-end ...`)"
        )
    items = {str(i): k for k, i in enumerate(forecaster.items)}
    return forecaster, version, items.get(request.item)


def _forecast(
    forecaster: DemandForecaster, index: int, request: OrderRequest, seed: int
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], list[Any]]:
    history = request.history
    if history is None or len(history) < MIN_HISTORY:
        raise InvalidInput(
            f"history must hold at least {MIN_HISTORY} days of the item's sales, oldest first"
        )
    x = features_before(
        np.asarray(history), pd.Timestamp(request.date), float(forecaster.scale[index])
    )
    mean, std, recal = forecaster.forecast(
        x[None, :],
        np.array([index]),
        seed=seed % 2**31,
        calibrated=request.planner == "calibrated",
    )
    return mean[0], std[0], recal


class PlanningFailed(ServiceError):
    """A failure of the server's own forecast or planner: a logged 500 with its cause, never a
    422 that blames the caller."""

    status_code = 500
    type = "planning_failed"


def _plan(
    runtime: InventoryRuntime,
    request: OrderRequest,
    inventory: np.ndarray[Any, Any],
    loc: np.ndarray[Any, Any],
    scale: np.ndarray[Any, Any],
    recal: list[Any],
    seed: int,
) -> tuple[dict[str, Any], int]:
    """The order and what is expected of it. The forecast demand is the network's Gaussian
    ``N(loc, scale^2)`` censored at 0 (``models.inventory.planner.demand_moments``): its mean and
    standard deviation are reported and the heuristic orders from that mean, so neither is ever
    negative; the planners sample the same censored distribution."""
    mean, std = demand_moments(loc, scale)
    expected: dict[str, Any] = {
        "demand_mean": mean.tolist(),
        "demand_std": std.tolist(),
        "demand_loc": loc.tolist(),
        "demand_scale": scale.tolist(),
    }
    if request.planner == "heuristic":
        return expected, heuristic_order(inventory, float(mean[0]), float(mean[1]))
    plan = plan_order(
        inventory, loc, scale, np.random.default_rng(seed), runtime.planner_config, recal
    )
    expected.update({"reward": plan.expected_reward, "sequence": plan.sequence.tolist()})
    return expected, plan.order


MIN_HISTORY = 28  # days the demand features look back
KEPT_HISTORY = 40  # days of logged outcomes an order without history is given


def with_logged_history(
    factory: sessionmaker[Session], request: OrderRequest, needed: int = MIN_HISTORY
) -> OrderRequest:
    """``request`` with its history taken from the outcomes the server logged for the item (and
    store) when it sends none: the demand of each of the ``KEPT_HISTORY`` days before its date,
    as far back as every day is known. [ours] A day without a logged outcome is not a day
    without sales, so the consecutive known days must cover ``needed``, else 422."""
    if request.history is not None:
        return request
    with session_scope(factory) as session:
        known = repository.logged_demand(
            session, request.item, request.store, request.date, KEPT_HISTORY
        )
    history: list[float] = []
    day = request.date - dt.timedelta(days=1)
    while len(history) < KEPT_HISTORY and day in known:
        history.append(known[day])
        day -= dt.timedelta(days=1)
    if len(history) < needed:
        store = "" if request.store is None else f" in store {request.store!r}"
        raise InvalidInput(
            f"no history sent, and the server has logged outcomes for only the {len(history)} "
            f"days before {request.date} of item {request.item!r}{store} ({needed} needed): "
            "send history, or report each day's sales through /webhooks/sales"
        )
    return request.model_copy(update={"history": history[::-1]})


FALLBACK_DAYS = 7


def _fallback(
    request: OrderRequest, inventory: np.ndarray[Any, Any], horizon: int
) -> tuple[dict[str, Any], int, str]:
    """[ours] An item the demand model does not know gets the 1.5 x E[D] heuristic with E[D] the
    mean of its last ``FALLBACK_DAYS`` days of sales (the response says so)."""
    history = request.history or []
    if len(history) < FALLBACK_DAYS:
        raise InvalidInput(
            f"the demand model does not know item {request.item!r}; the heuristic it falls "
            f"back to needs at least {FALLBACK_DAYS} days of its history"
        )
    recent = np.asarray(history[-FALLBACK_DAYS:], dtype=np.float64)
    mean, std = float(recent.mean()), float(recent.std())
    expected: dict[str, Any] = {
        "demand_mean": [mean] * horizon,
        "demand_std": [std] * horizon,
        "demand_loc": [mean] * horizon,  # the same keys as a model's answer
        "demand_scale": [std] * horizon,
    }
    reason = (
        f"the demand model does not know item {request.item!r}: ordered by the 1.5 x E[D] "
        f"heuristic with E[D] the mean of its last {FALLBACK_DAYS} days"
    )
    expected["fallback"] = reason
    return expected, heuristic_order(inventory, mean, mean), reason


def order(
    factory: sessionmaker[Session], runtime: InventoryRuntime, request: OrderRequest
) -> OrderResponse:
    if len(request.inventory) != runtime.settings.inventory_shelf_life:
        raise InvalidInput(
            f"inventory must list units expiring in 1..L days, "
            f"L = {runtime.settings.inventory_shelf_life}"
        )
    event_id = request.event_id or new_event_id()
    seed = event_seed("order", event_id)
    inventory = np.asarray(request.inventory, dtype=np.float64)
    forecaster, version, index = _served_model(runtime, request)
    request = with_logged_history(factory, request, FALLBACK_DAYS if index is None else MIN_HISTORY)
    if index is None:
        horizon = forecaster.model.config.horizon
        expected, quantity, reason = _fallback(request, inventory, horizon)
        forecast = {"mean": expected["demand_mean"], "std": expected["demand_std"]}
        # not the model's forecast: never a calibration point
        return _log_order(factory, request, event_id, inventory, "heuristic", None, forecast,
                          quantity, expected, is_calibration=False, fallback=reason)  # fmt: skip
    mean, std, recal = _forecast(forecaster, index, request, seed)
    try:
        expected, quantity = _plan(runtime, request, inventory, mean, std, recal, seed)
    except ModelInputError as exc:  # the server's own forecast or state, not the request
        log.exception(
            "planning the order of item %s on %s (%s) failed: %s",
            request.item, request.date, request.planner, exc,
        )  # fmt: skip
        raise PlanningFailed(
            f"planning the order of item {request.item!r} on {request.date} failed inside the "
            "server (logged); the request itself is valid"
        ) from exc
    forecast = {"mean": mean.tolist(), "std": std.tolist()}  # the Gaussian (loc, scale)
    calibration = is_calibration_order(event_id, runtime.settings.inventory_calibration_fraction)
    return _log_order(factory, request, event_id, inventory, request.planner, version, forecast,
                      quantity, expected, is_calibration=calibration)  # fmt: skip


def _log_order(
    factory: sessionmaker[Session],
    request: OrderRequest,
    event_id: str,
    inventory: np.ndarray[Any, Any],
    planner: str,
    version: int | None,
    forecast: dict[str, Any],
    quantity: int,
    expected: dict[str, Any],
    *,
    is_calibration: bool,
    fallback: str | None = None,
) -> OrderResponse:
    """Commit the order, then answer it (a taken event id is a 409 and writes nothing)."""
    row = {
        "event_id": event_id,
        "item": request.item,
        "store": request.store,
        "day": request.date,
        "inventory": inventory.tolist(),
        "planner": planner,
        "model_version": version,
        "forecast": forecast,
        "order_quantity": quantity,
        "expected": expected,
        "is_calibration": is_calibration,
    }
    repository.insert_order(factory, row)
    return OrderResponse(
        event_id=event_id,
        order_quantity=quantity,
        planner=planner,
        model_version=version,
        expected=expected,
        fallback=fallback,
    )


def record_sales(
    factory: sessionmaker[Session], request: SalesRequest, runtime: InventoryRuntime | None = None
) -> SalesResponse:
    """Log a day's outcome once. [ours] Unreported waste and stock-outs are derived from the
    logged inventory with expected (proportional) issuing; sales alone stand in for demand."""
    with session_scope(factory) as session:
        order_row = repository.order_by_event(session, request.event_id)
        if order_row is None:
            raise NotFound(f"unknown event {request.event_id!r}")
        demand = float(request.demand if request.demand is not None else request.sales or 0.0)
        day = step(np.asarray(order_row.inventory), 0.0, demand, issuing="proportional")
        outcome = {
            "demand": demand,
            "sales": float(request.sales if request.sales is not None else day.sales),
            "waste": float(request.waste if request.waste is not None else day.waste),
            "stockouts": float(
                request.stockouts if request.stockouts is not None else day.stockouts
            ),
        }
        prior = repository.outcome_of(session, order_row.id)
        if prior is not None:
            logged = {k: getattr(prior, k) for k in outcome}
            if logged != outcome:
                raise Conflict(f"event {request.event_id!r} already has outcome {logged}")
            return SalesResponse(event_id=request.event_id, status="duplicate", **logged)
        repository.add_outcome(session, order_row.id, outcome)
        try:
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict("this outcome was recorded concurrently") from exc
    if runtime is not None:
        with runtime.lock:
            runtime.outcomes_since_refit += 1
    return SalesResponse(event_id=request.event_id, status="recorded", **outcome)


def kpis(factory: sessionmaker[Session], query: KpiQuery) -> list[KpiRow]:
    """Shipped (units ordered), waste, stock-outs and reward per planner (and item, and day) of
    the outcomes ``query`` selects."""
    with session_scope(factory) as session:
        rows = repository.kpi_rows(session, query)
    groups: dict[tuple[str | None, Any, str], list[Any]] = defaultdict(list)
    for row in rows:
        item = row.item if query.by_item else None
        day = row.day if query.by_day else None
        groups[(item, day, row.planner)].append(row)
    out = []
    for (item, day, planner), members in sorted(
        groups.items(), key=lambda kv: (str(kv[0][0]), str(kv[0][1]), kv[0][2])
    ):
        shipped = float(sum(m.order_quantity for m in members))
        wasted = float(sum(m.waste for m in members))
        stockouts = float(sum(m.stockouts for m in members))
        demand = float(sum(m.demand for m in members))
        out.append(
            KpiRow(
                item=item,
                day=day,
                planner=planner,
                days=len(members),
                shipped=shipped,
                wasted=wasted,
                stockouts=stockouts,
                demand=demand,
                waste_percent=100.0 * wasted / shipped if shipped else 0.0,
                stockout_percent=100.0 * stockouts / demand if demand else 0.0,
                reward=-(wasted + stockouts),
            )
        )
    return out
