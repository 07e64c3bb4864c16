"""HTTP endpoints of the inventory domain."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from pydantic import ValidationError

from caldec.service.core.deps import (
    InventoryAdminKey,
    InventoryDecideKey,
    InventoryFeedbackKey,
    InventoryReadKey,
    SessionFactoryDep,
    Signed,
    check_every_store,
    check_store,
)
from caldec.service.core.errors import InvalidInput
from caldec.service.inventory.access import visible_scopes
from caldec.service.inventory.metrics import ORDERS, SALES
from caldec.service.inventory.runtime import InventoryRuntime
from caldec.service.inventory.schemas import (
    EvaluateRequest,
    EvaluateResponse,
    KpiQuery,
    KpiRow,
    OrderRequest,
    OrderResponse,
    OrdersRequest,
    OrdersResponse,
    SalesRequest,
    SalesResponse,
)

router = APIRouter(tags=["inventory"])
# Each handler imports the planner and its demand model (numba, pandas, torch: the `inventory`
# extra) when first called, so that the bandit service starts without them; a missing extra
# is a 501 (service/core/extras.py).
# Every route needs a key with the inventory grant (403 otherwise), and one limited to some
# stores may only name those (service/core/deps.py, service/inventory/access.py).


def _runtime(request: Request) -> InventoryRuntime:
    runtime: InventoryRuntime = request.app.state.inventory
    return runtime


InventoryDep = Annotated[InventoryRuntime, Depends(_runtime)]


@router.post("/order", response_model=OrderResponse)
def order(
    body: OrderRequest, factory: SessionFactoryDep, runtime: InventoryDep, key: InventoryDecideKey
) -> OrderResponse:
    """Plan today's order for one item; the decision is logged before the answer."""
    check_store(key, body.store)
    from caldec.service.inventory import service as planning

    response = planning.order(factory, runtime, body)
    ORDERS.labels(response.planner).inc()
    return response


@router.post("/orders", response_model=OrdersResponse)
def orders(
    body: OrdersRequest, factory: SessionFactoryDep, runtime: InventoryDep, key: InventoryDecideKey
) -> OrdersResponse:
    """Plan every item of one store-day in one request (one forecast pass, one vectorised
    plan); the orders are logged together, all or none, before the answer."""
    check_store(key, body.store)
    from caldec.service.inventory import service as planning

    response = planning.orders(factory, runtime, body)
    for answer in response.orders:
        ORDERS.labels(answer.planner).inc()
    return response


@router.post("/orders/evaluate", response_model=EvaluateResponse)
def evaluate(
    body: EvaluateRequest,
    factory: SessionFactoryDep,
    runtime: InventoryDep,
    key: InventoryDecideKey,
) -> EvaluateResponse:
    """What-if: the expected waste, stock-outs and cost distribution over the horizon of each
    item's quantity (or the planner's order). Logs nothing."""
    check_store(key, body.store)
    from caldec.service.inventory import service as planning

    return planning.evaluate(factory, runtime, body)


@router.post("/webhooks/sales", response_model=SalesResponse)
def sales(
    body: SalesRequest,
    factory: SessionFactoryDep,
    runtime: InventoryDep,
    key: InventoryFeedbackKey,
    _signed: Signed,
) -> SalesResponse:
    """Record the outcome of an order's day (idempotent per event), of the order in ``store``
    or, without it, the one with that id among the stores the key may use."""
    if "store" in body.model_fields_set:  # null names the orders without a store
        check_store(key, body.store)
    from caldec.service.inventory.outcomes import record_sales

    response = record_sales(factory, body, runtime, key)
    SALES.labels(response.status).inc()
    return response


KPI_PARAMETERS = {"from": "start", "to": "end", "store": "store", "event_prefix": "event_prefix",
                  "by_item": "by_item", "by_day": "by_day"}  # fmt: skip


@router.get("/inventory/kpis", response_model=list[KpiRow])
def kpis(
    request: Request,
    factory: SessionFactoryDep,
    key: InventoryReadKey,
    by_item: bool = False,
    by_day: bool = False,
    start: Annotated[str | None, Query(alias="from", max_length=10)] = None,
    end: Annotated[str | None, Query(alias="to", max_length=10)] = None,
    store: Annotated[str | None, Query(max_length=100)] = None,
    event_prefix: Annotated[str | None, Query(max_length=128)] = None,
) -> list[KpiRow]:
    """Shipped, waste, stock-outs, their percentages and reward per planner (and item, and day)
    of the outcomes on days ``from..to`` (inclusive, YYYY-MM-DD), of one ``store``, of the
    orders whose event id starts with ``event_prefix`` (case-sensitive; a replay's runs record
    theirs). An unknown parameter is a 422, not an unfiltered total. A key limited to some
    stores sums only theirs, and naming another store is a 403."""
    from caldec.service.inventory import service as planning

    unknown = sorted(set(request.query_params) - set(KPI_PARAMETERS))
    if unknown:
        raise InvalidInput(
            f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(KPI_PARAMETERS)}"
        )
    values = {"start": start, "end": end, "store": store, "event_prefix": event_prefix}
    try:
        query = KpiQuery.model_validate({**values, "by_item": by_item, "by_day": by_day})
    except ValidationError as exc:
        first = exc.errors()[0]
        names = {field: name for name, field in KPI_PARAMETERS.items()}
        where = ".".join(names.get(str(part), str(part)) for part in first["loc"]) or "query"
        raise InvalidInput(f"{where}: {first['msg']}") from exc
    if query.store is not None:
        check_store(key, query.store)
    return planning.kpis(factory, query, visible_scopes(key))


@router.post("/inventory/refit")
def refit(
    factory: SessionFactoryDep, runtime: InventoryDep, key: InventoryAdminKey
) -> dict[str, Any]:
    """Refit the demand model's recalibrators on held-out logged outcomes (the model every
    store shares: an admin key with inventory access to every store)."""
    check_every_store(key, "the refit of the shared demand model")
    from caldec.service.inventory.refit import refit_demand

    return refit_demand(factory, runtime)
