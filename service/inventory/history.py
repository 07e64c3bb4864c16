"""An item's sales history for its forecast: the one the request sends, or the outcomes the
server logged through ``/webhooks/sales``."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.db import session_scope
from caldec.service.core.errors import InvalidInput
from caldec.service.inventory import repository
from caldec.service.inventory.schemas import OrderRequest

MIN_HISTORY = 28  # days the demand features look back
KEPT_HISTORY = 56  # days of logged outcomes an order without history is given (28 + the
# count model's level window)
FALLBACK_DAYS = 7  # days the heuristic of an item the model does not know averages


def logged_histories(
    factory: sessionmaker[Session],
    wanted: Sequence[tuple[str, int]],
    store: str | None,
    date: dt.date,
) -> dict[str, list[float]]:
    """Per ``(item, days needed)``, the demand of each of the ``KEPT_HISTORY`` days before
    ``date`` that the server logged for the item (and store), oldest first, as far back as
    every day is known (one query for all). [ours] A day without a logged outcome is not a day
    without sales, so the consecutive known days must cover what the item needs, else 422."""
    if not wanted:
        return {}
    with session_scope(factory) as session:
        known = repository.logged_demand(
            session, [item for item, _ in wanted], store, date, KEPT_HISTORY
        )
    out: dict[str, list[float]] = {}
    for item, needed in wanted:
        history: list[float] = []
        day = date - dt.timedelta(days=1)
        while len(history) < KEPT_HISTORY and day in known[item]:
            history.append(known[item][day])
            day -= dt.timedelta(days=1)
        if len(history) < needed:
            where = "" if store is None else f" in store {store!r}"
            raise InvalidInput(
                f"no history sent, and the server has logged outcomes for only the "
                f"{len(history)} days before {date} of item {item!r}{where} ({needed} needed): "
                "send history, or report each day's sales through /webhooks/sales"
            )
        out[item] = history[::-1]
    return out


def with_logged_history(
    factory: sessionmaker[Session], request: OrderRequest, needed: int = MIN_HISTORY
) -> OrderRequest:
    """``request`` with its history taken from the server's log when it sends none."""
    if request.history is not None:
        return request
    filled = logged_histories(factory, [(request.item, needed)], request.store, request.date)
    return request.model_copy(update={"history": filled[request.item]})
