"""A logged order read back with its sales outcome (``GET /events/{event_id}``,
``service/events.py``)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.db import session_scope
from caldec.service.core.principal import Principal
from caldec.service.core.schemas import iso_utc
from caldec.service.inventory.access import find_order
from caldec.service.inventory.tables import OrderRow, SalesRow


def order_view(
    factory: sessionmaker[Session],
    event_id: str,
    principal: Principal | None,
    store: str | None = None,
) -> dict[str, Any] | None:
    """A logged ``/order`` with its outcome, of the orders ``principal`` may see (``None`` in
    open mode: every order); ``None`` when there is none it may see, exactly as for an unknown
    id. ``store`` names the order's store (``""``: the orders without one); without it an id
    used by orders of several stores the key may see is a ``Conflict`` (409) that says to name
    the store (``?store=``)."""
    with session_scope(factory) as session:
        order = find_order(session, event_id, principal, store, "?store=")
        return None if order is None else _order_view(session, order)


def _order_view(session: Session, order: OrderRow) -> dict[str, Any]:
    sales = session.scalars(select(SalesRow).where(SalesRow.order_id == order.id)).first()
    return {
        "kind": "order",
        "event_id": order.event_id,
        "item": order.item,
        "store": order.store,
        "date": order.day.isoformat(),
        "created_at": iso_utc(order.created_at),
        "planner": order.planner,
        "model_version": order.model_version,
        "inventory": order.inventory,
        "order_quantity": order.order_quantity,
        "expected": order.expected,
        "outcome": None
        if sales is None
        else {
            "demand": sales.demand,
            "sales": sales.sales,
            "waste": sales.waste,
            "stockouts": sales.stockouts,
            "created_at": iso_utc(sales.created_at),
        },
    }
