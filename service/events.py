"""``GET /events/{event_id}``: one logged event of either domain, read back (a ``/choose-arm``
decision with its rewards, or an ``/order`` with its sales outcome). It composes the domains,
as ``service/app.py`` does; each domain reads its own rows.

Event ids are unique per policy and per store, not across them: the id is resolved among the
policies and stores the caller's key may read (``?policy=`` or ``?store=`` narrows it). What a
key may not read is exactly as unknown as an id nobody used (the same 404); an id that several
readable policies or stores use is a 409 that asks to name one.
"""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query

from caldec.service.bandits.events import decision_views
from caldec.service.core.deps import Cursor, PageLimit, ReadKey, SessionFactoryDep, SettingsDep
from caldec.service.core.errors import Conflict, NotFound
from caldec.service.core.schemas import NAME_PATTERN
from caldec.service.inventory.events import order_view

router = APIRouter()
_EVENT_ID = re.compile(NAME_PATTERN)
_RULE = "1-128 of A-Z a-z 0-9 _ . : -"


@router.get("/events/{event_id}", tags=["decisions"])
def get_event(
    event_id: Annotated[str, Path(min_length=1, max_length=200)],
    factory: SessionFactoryDep,
    settings: SettingsDep,
    key: ReadKey,
    policy: Annotated[str | None, Query(min_length=1, max_length=200)] = None,
    # "" names the orders made without a store
    store: Annotated[str | None, Query(max_length=200)] = None,
    messages_after: Cursor = 0,
    messages_limit: PageLimit = None,
) -> dict[str, Any]:
    """A logged ``/choose-arm`` decision (``kind: decision``) with the reward it learned and a
    page of its reward messages (the next page: ``?messages_after=<reward_messages_next>``),
    or an ``/order`` (``kind: order``) with its sales outcome."""
    if len(event_id) > 128 or not _EVENT_ID.fullmatch(event_id):
        raise NotFound(f"unknown event (event ids are {_RULE})")
    if policy is not None and store is not None:
        raise NotFound(f"unknown event {event_id!r} (name a policy or a store, not both)")
    for name in (policy, store or None):
        if name is not None and (len(name) > 100 or not _EVENT_ID.fullmatch(name)):
            raise NotFound(f"unknown event {event_id!r}")
    limit = min(messages_limit or settings.page_limit, settings.page_limit)
    found: list[dict[str, Any]] = []
    if store is None:
        allowed = None if key is None else key.policies
        found += decision_views(
            factory, event_id, allowed, policy, messages_after=messages_after, messages_limit=limit
        )
    if policy is None:
        order = order_view(factory, event_id, key, store=store)
        if order is not None:
            found.append(order)
    if not found:
        raise NotFound(f"unknown event {event_id!r}")
    if len(found) > 1:
        raise Conflict(
            f"event id {event_id!r} names {len(found)} events this key may read (event ids are "
            "unique per policy and per store); name one with ?policy= or ?store="
        )
    return found[0]
