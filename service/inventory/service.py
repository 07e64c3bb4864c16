"""What the inventory endpoints do: plan an order, record a day's sales, report KPIs.

As for bandits, an order is committed before its answer and an outcome before its 200. The
serving demand model is ``service.inventory.runtime``'s; its refit is ``service.inventory.refit``.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.calibration.split import event_seed
from models.inventory.features import features_before
from models.inventory.perishable import step
from models.inventory.planner import heuristic_order, plan_order
from models.inventory.recalibration import is_calibration_order
from service.db import new_event_id, session_scope
from service.errors import Conflict, InvalidInput, NotFound
from service.inventory import repository
from service.inventory.runtime import InventoryRuntime
from service.inventory.schemas import (
    KpiRow,
    OrderRequest,
    OrderResponse,
    SalesRequest,
    SalesResponse,
)


def _forecast(
    runtime: InventoryRuntime, request: OrderRequest, seed: int
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], list[Any], int]:
    forecaster, version = runtime.serving(
        "no demand model is loaded: train one with `caldec inventory train` "
        "and set CALDEC_INVENTORY_MODEL"
    )
    items = {str(i): k for k, i in enumerate(forecaster.items)}
    if request.item not in items:
        raise InvalidInput(f"the demand model does not know item {request.item!r}")
    if request.history is None or len(request.history) < 28:
        raise InvalidInput("history must hold at least 28 days of the item's sales, oldest first")
    index = items[request.item]
    x = features_before(
        np.asarray(request.history), pd.Timestamp(request.date), float(forecaster.scale[index])
    )
    mean, std, recal = forecaster.forecast(
        x[None, :],
        np.array([index]),
        seed=seed % 2**31,
        calibrated=request.planner == "calibrated",
    )
    return mean[0], std[0], recal, version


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
    mean, std, recal, version = _forecast(runtime, request, seed)
    inventory = np.asarray(request.inventory, dtype=np.float64)
    expected: dict[str, Any] = {"demand_mean": mean.tolist(), "demand_std": std.tolist()}
    if request.planner == "heuristic":
        quantity = heuristic_order(inventory, float(mean[0]), float(mean[1]))
    else:
        plan = plan_order(
            inventory, mean, std, np.random.default_rng(seed), runtime.planner_config, recal
        )
        quantity = plan.order
        expected.update({"reward": plan.expected_reward, "sequence": plan.sequence.tolist()})
    row = {
        "event_id": event_id,
        "item": request.item,
        "store": request.store,
        "day": request.date,
        "inventory": inventory.tolist(),
        "planner": request.planner,
        "model_version": version,
        "forecast": {"mean": mean.tolist(), "std": std.tolist()},
        "order_quantity": quantity,
        "expected": expected,
        "is_calibration": is_calibration_order(
            event_id, runtime.settings.inventory_calibration_fraction
        ),
    }
    repository.insert_order(factory, row)
    return OrderResponse(
        event_id=event_id,
        order_quantity=quantity,
        planner=request.planner,
        model_version=version,
        expected=expected,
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


def kpis(factory: sessionmaker[Session], by_item: bool) -> list[KpiRow]:
    """Shipped (units ordered), waste, stock-outs and reward per planner (and item)."""
    with session_scope(factory) as session:
        rows = repository.kpi_rows(session)
    groups: dict[tuple[str | None, str], list[Any]] = defaultdict(list)
    for row in rows:
        groups[(row.item if by_item else None, row.planner)].append(row)
    out = []
    for (item, planner), members in sorted(
        groups.items(), key=lambda kv: (str(kv[0][0]), kv[0][1])
    ):
        shipped = float(sum(m.order_quantity for m in members))
        wasted = float(sum(m.waste for m in members))
        stockouts = float(sum(m.stockouts for m in members))
        demand = float(sum(m.demand for m in members))
        out.append(
            KpiRow(
                item=item,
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
