"""A day's sales outcome of a logged order (``POST /webhooks/sales``): found among the orders
the caller may see, checked against what the order's stock allows, logged once.

[ours] The day's stock is the order's logged inventory: what is on the shelf when the day's
demand comes. The pipeline and the order itself arrive after the day's sales and spoilage
(``models/inventory/perishable.py``, step 4), so they add nothing to that day. Hence, with
``stock = sum(inventory)`` and ``expiring = inventory[0]`` (the units whose last day it is):

- ``sales <= demand`` and ``sales <= stock``;
- ``waste <= expiring`` and ``waste <= stock - sales`` (a sold unit is not thrown away);
- ``stockouts <= demand - sales`` (the demand left unmet).

An outcome outside these is a 422 and writes nothing. Values not reported are derived: sales
``min(demand, stock)``, waste from selling those sales by the order's issuing rule (expected,
proportional issuing, or FIFO where the order was planned under it), stock-outs
``demand - sales``; demand not reported is the sales plus the stock-outs reported.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.models.inventory.perishable import step
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict, InvalidInput, NotFound
from caldec.service.core.principal import Principal
from caldec.service.inventory import repository
from caldec.service.inventory.access import find_order
from caldec.service.inventory.runtime import InventoryRuntime
from caldec.service.inventory.schemas import SalesRequest, SalesResponse
from caldec.service.inventory.tables import OrderRow

REL_TOL = 1e-9  # [ours] rounding slack of the comparisons, relative to the values compared


def _above(value: float, limit: float) -> bool:
    return value > limit + REL_TOL * max(1.0, abs(limit), abs(value))


def _units(value: float) -> str:
    return f"{value:.6g}"


def consistent_outcome(order: OrderRow, request: SalesRequest) -> dict[str, float]:
    """The outcome ``request`` reports for ``order``, its missing values derived; a 422
    (``InvalidInput``) for one the order's stock does not allow (module docstring)."""
    inventory = np.asarray(order.inventory, dtype=np.float64)
    stock, expiring = float(inventory.sum()), float(inventory[0])
    if request.demand is not None:
        demand = float(request.demand)
    else:  # sales are reported (the schema's rule): they and the stock-outs stand in for demand
        demand = float(request.sales or 0.0) + float(request.stockouts or 0.0)
    sales = float(request.sales) if request.sales is not None else min(demand, stock)
    if _above(sales, demand):
        raise InvalidInput(f"sales ({_units(sales)}) are more than the demand ({_units(demand)})")
    if _above(sales, stock):
        raise InvalidInput(
            f"sales ({_units(sales)}) are more than the stock on hand ({_units(stock)} units: "
            f"the inventory logged with order {order.event_id!r})"
        )
    sales = min(sales, stock)
    fifo = (order.parameters or {}).get("issuing") == "fifo"
    day = step(inventory, 0.0, sales, issuing="fifo" if fifo else "proportional")
    spoilable = max(0.0, min(expiring, stock - sales))
    if request.waste is not None and _above(float(request.waste), spoilable):
        raise InvalidInput(
            f"waste ({_units(request.waste)}) is more than could spoil: at most "
            f"{_units(spoilable)} units (of the {_units(expiring)} whose last day it was, the "
            f"{_units(stock)} in stock less the {_units(sales)} sold)"
        )
    unmet = max(0.0, demand - sales)
    if request.stockouts is not None and _above(float(request.stockouts), unmet):
        raise InvalidInput(
            f"stockouts ({_units(request.stockouts)}) are more than the demand left unmet "
            f"({_units(unmet)}: demand {_units(demand)} less sales {_units(sales)})"
        )
    return {
        "demand": demand,
        "sales": float(request.sales) if request.sales is not None else sales,
        "waste": float(request.waste) if request.waste is not None else float(day.waste),
        "stockouts": float(request.stockouts) if request.stockouts is not None else unmet,
    }


def _requested_store(request: SalesRequest) -> str | None:
    """The scope the request names: its store, ``""`` for an explicit ``"store": null`` (the
    orders without a store), ``None`` when it names none (resolved among the caller's)."""
    if "store" not in request.model_fields_set:
        return None
    return request.store if request.store is not None else ""


def record_sales(
    factory: sessionmaker[Session],
    request: SalesRequest,
    runtime: InventoryRuntime | None = None,
    principal: Principal | None = None,
) -> SalesResponse:
    """Log a day's outcome once (module docstring); the order is the one ``principal`` may see
    (404 like an unknown id otherwise, 409 when its id is ambiguous among the caller's
    stores)."""
    with session_scope(factory) as session:
        order = find_order(
            session, request.event_id, principal, _requested_store(request), "'store' in the body"
        )
        if order is None:
            raise NotFound(f"unknown event {request.event_id!r}")
        outcome = consistent_outcome(order, request)
        prior = repository.outcome_of(session, order.id)
        if prior is not None:
            logged = {k: getattr(prior, k) for k in outcome}
            if logged != outcome:
                raise Conflict(f"event {request.event_id!r} already has outcome {logged}")
            return SalesResponse(event_id=request.event_id, status="duplicate", **logged)
        repository.add_outcome(session, order.id, outcome)
        try:
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict("this outcome was recorded concurrently") from exc
    if runtime is not None:
        with runtime.lock:
            runtime.outcomes_since_refit += 1
    return SalesResponse(event_id=request.event_id, status="recorded", **outcome)
