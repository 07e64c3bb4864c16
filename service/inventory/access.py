"""Which orders a key may touch: orders live in scopes (their store, or ``""`` for an order
without one), an event id is unique per scope, and a key's inventory grant may be limited to
some stores (``Principal.stores``).

An order the key may not see is answered exactly like an unknown event id; an id that names
orders of several stores the key may see is a 409 that says to name the store.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from caldec.service.core.errors import Conflict
from caldec.service.core.principal import Principal
from caldec.service.inventory import repository
from caldec.service.inventory.tables import OrderRow

NO_STORE = ""  # the scope of orders without a store


def scope_of(store: str | None) -> str:
    """The scope an order of ``store`` is logged in."""
    return NO_STORE if store is None else store


def visible_scopes(principal: Principal | None) -> frozenset[str] | None:
    """The scopes the key may read (``None``: every scope, the storeless one included)."""
    if principal is None or principal.stores is None:
        return None
    return principal.stores


def find_order(
    session: Session,
    event_id: str,
    principal: Principal | None,
    store: str | None = None,
    how_to_name: str = "'store'",
) -> OrderRow | None:
    """The order ``event_id`` that ``principal`` may see (``None`` in open mode: every order).

    ``store`` names its scope (``""``: the orders without a store); without it the id is
    resolved among the scopes the key may see, and an id found in several of them is a
    ``Conflict`` that lists only those and says how to name the store (``how_to_name``).
    ``None`` when there is no such order the key may see."""
    if principal is not None and not principal.inventory:
        return None
    if store is not None:
        if principal is not None and not principal.may_use_store(store or None):
            return None
        return repository.order_in_scope(session, store, event_id)
    found = repository.orders_by_event(session, event_id, visible_scopes(principal), limit=11)
    if len(found) > 1:
        named = ", ".join(repr(o.scope) if o.scope else "(no store)" for o in found[:10])
        raise Conflict(
            f"event {event_id!r} is the id of orders in several stores ({named}"
            f"{', ...' if len(found) > 10 else ''}): name the store ({how_to_name})"
        )
    return found[0] if found else None
