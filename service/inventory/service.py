"""What the inventory endpoints do: plan orders (one item, a store-day, what-ifs), record a
day's sales (``service.inventory.outcomes``), report KPIs. The planning itself is
``service.inventory.ordering``'s.

As for bandits, an order is committed before its answer and an outcome before its 200. The
serving demand model is ``service.inventory.runtime``'s; its refit is ``service.inventory.refit``.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections import defaultdict
from collections.abc import Collection
from dataclasses import asdict
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.errors import ModelInputError
from caldec.models.events import event_seed
from caldec.models.inventory.whatif import evaluate_order
from caldec.service.core.db import new_event_id, session_scope
from caldec.service.core.errors import InvalidInput
from caldec.service.inventory import repository
from caldec.service.inventory.ordering import (
    Decision,
    Entry,
    PlanningFailed,
    decide,
    entry_of,
    item_to_plan,
    order_row,
    planner_config,
    prepare,
    within_bound,
)
from caldec.service.inventory.runtime import InventoryRuntime
from caldec.service.inventory.schemas import (
    CostSummary,
    EvaluateRequest,
    EvaluateResponse,
    KpiQuery,
    KpiRow,
    OrderRequest,
    OrderResponse,
    OrdersRequest,
    OrdersResponse,
    WhatIf,
)

log = logging.getLogger("caldec.inventory")


def _log(
    factory: sessionmaker[Session], decisions: list[Decision], version: int,
    runtime: InventoryRuntime, date: dt.date, store: str | None, batch_id: str | None,
) -> list[OrderResponse]:  # fmt: skip
    """Commit the orders (all or none), then answer them."""
    fraction = runtime.settings.inventory_calibration_fraction
    rows = [order_row(d, date, store, version, fraction, batch_id) for d in decisions]
    repository.insert_orders(factory, rows)
    return [
        OrderResponse(
            event_id=row["event_id"],
            item=row["item"],
            order_quantity=row["order_quantity"],
            planner=row["planner"],
            model_version=row["model_version"],
            expected=row["expected"],
            parameters=row["parameters"],
            fallback=d.prepared.fallback,
        )
        for d, row in zip(decisions, rows, strict=True)
    ]


def order(
    factory: sessionmaker[Session], runtime: InventoryRuntime, request: OrderRequest
) -> OrderResponse:
    """One item's order (``POST /order``)."""
    event_id = request.event_id or new_event_id()
    entry = entry_of(runtime, request, event_id)
    seed = event_seed("order", event_id)
    prepared, version = prepare(
        factory, runtime, [entry], request.date, request.store,
        request.planner == "calibrated", seed,
    )  # fmt: skip
    decisions = decide(runtime, prepared, request.planner)
    return _log(factory, decisions, version, runtime, request.date, request.store, None)[0]


MAX_BATCH_AGES = 6000  # [ours] items x shelf life one request may plan (the planner's work)


def _batch_entries(runtime: InventoryRuntime, request: OrdersRequest, batch_id: str) -> list[Entry]:
    for item in request.items:
        if item.event_id is None and len(batch_id) + 1 + len(item.item) > 128:
            raise InvalidInput(
                f"item {item.item!r}: its default event id {batch_id}-{item.item} would be over "
                "128 characters; give the item an event_id or the request a shorter one"
            )
    entries = [
        entry_of(
            runtime,
            item,
            item.event_id or f"{batch_id}-{item.item}",
            request.parameters,
            getattr(item, "quantity", None),
        )  # fmt: skip
        for item in request.items
    ]
    ages = sum(e.rules.shelf_life for e in entries)
    if ages > MAX_BATCH_AGES:
        raise InvalidInput(
            f"the batch asks to plan {len(entries)} items with {ages} shelf ages in all, more "
            f"than the {MAX_BATCH_AGES} one request may: split it"
        )
    return entries


def orders(
    factory: sessionmaker[Session], runtime: InventoryRuntime, request: OrdersRequest
) -> OrdersResponse:
    """Every item of one store-day (``POST /orders``): one forecast pass, one vectorised plan,
    one transaction. An item's event id defaults to ``{event_id}-{item}``."""
    batch_id = request.event_id or new_event_id()
    entries = _batch_entries(runtime, request, batch_id)
    _taken_twice([e.event_id for e in entries])
    prepared, version = prepare(
        factory, runtime, entries, request.date, request.store,
        request.planner == "calibrated", event_seed("orders", batch_id),
    )  # fmt: skip
    decisions = decide(runtime, prepared, request.planner)
    answers = _log(factory, decisions, version, runtime, request.date, request.store, batch_id)
    return OrdersResponse(event_id=batch_id, orders=answers)


def _taken_twice(ids: list[str]) -> None:
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise InvalidInput(f"event_id(s) given to two items: {', '.join(twice[:10])}")


def evaluate(
    factory: sessionmaker[Session], runtime: InventoryRuntime, request: EvaluateRequest
) -> EvaluateResponse:
    """What-ifs (``POST /orders/evaluate``): each item's quantity (or the planner's order) scored
    over its forecast's demand samples, calibrated unless the planner is the uncalibrated one.
    Nothing is logged, and no event id is taken."""
    batch_id = request.event_id or new_event_id()
    entries = _batch_entries(runtime, request, batch_id)
    _taken_twice([e.event_id for e in entries])
    prepared, version = prepare(
        factory, runtime, entries, request.date, request.store,
        request.planner != "uncalibrated", event_seed("orders", batch_id),
    )  # fmt: skip
    unplanned = [p for p in prepared if p.entry.quantity is None]
    planned = {d.prepared.entry.item: d for d in decide(runtime, unplanned, request.planner)}
    config = planner_config(runtime, prepared)
    out = []
    for p in prepared:
        e = p.entry
        decision = planned.get(e.item)
        requested = e.quantity if decision is None else decision.quantity
        quantity = int(e.rules.feasible(float(requested or 0)))
        within_bound(e.item, quantity)
        planner = request.planner if decision is None else decision.planner
        try:
            result = evaluate_order(item_to_plan(p), float(quantity), config)
        except ModelInputError as exc:
            log.exception("the what-if of item %s failed: %s", e.item, exc)
            raise PlanningFailed(
                f"the what-if of item {e.item!r} failed inside the server (logged)"
            ) from exc
        cost = result.cost
        out.append(
            WhatIf(
                item=e.item,
                quantity=quantity,
                requested_quantity=e.quantity,
                planner=planner,
                model_version=None if p.fallback else version,
                sequence=result.sequence.tolist(),
                expected_waste=result.waste.tolist(),
                expected_stockouts=result.stockouts.tolist(),
                cost=CostSummary(
                    mean=float(cost.mean()),
                    std=float(cost.std()),
                    p5=float(np.percentile(cost, 5)),
                    p50=float(np.percentile(cost, 50)),
                    p95=float(np.percentile(cost, 95)),
                ),
                demand_mean=p.mean.tolist(),
                parameters=asdict(e.rules),
                fallback=p.fallback,
            )
        )
    return EvaluateResponse(evaluations=out)


def kpis(
    factory: sessionmaker[Session], query: KpiQuery, scopes: Collection[str] | None = None
) -> list[KpiRow]:
    """Shipped (units ordered), waste, stock-outs and reward per planner (and item, and day) of
    the outcomes ``query`` selects, of the orders in ``scopes`` (``None``: every order)."""
    with session_scope(factory) as session:
        rows = repository.kpi_rows(session, query, scopes)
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
        cost = float(
            sum(
                _unit_cost(m, "waste_cost") * m.waste + _unit_cost(m, "stockout_cost") * m.stockouts
                for m in members
            )
        )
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
                cost=cost,
            )
        )
    return out


def _unit_cost(row: Any, name: str) -> float:
    """An order's unit cost (1, the paper's, for orders logged before rules were kept)."""
    return float((row.parameters or {}).get(name, 1.0))
