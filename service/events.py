"""``GET /events/{event_id}``: one logged event of either domain, read back (a ``/choose-arm``
decision with its rewards, or an ``/order`` with its sales outcome). It composes the domains,
as ``service/app.py`` does; each domain reads its own rows."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Path

from caldec.service.bandits.events import decision_view
from caldec.service.deps import ReadKey, SessionFactoryDep
from caldec.service.errors import NotFound
from caldec.service.inventory.events import order_view
from caldec.service.schemas import NAME_PATTERN

router = APIRouter()
_EVENT_ID = re.compile(NAME_PATTERN)


@router.get("/events/{event_id}", tags=["decisions"])
def get_event(
    event_id: Annotated[str, Path(min_length=1, max_length=200)],
    factory: SessionFactoryDep,
    key: ReadKey,
) -> dict[str, Any]:
    """A logged ``/choose-arm`` decision (``kind: decision``) with the reward it learned and
    every reward message, or an ``/order`` (``kind: order``) with its sales outcome."""
    if len(event_id) > 128 or not _EVENT_ID.fullmatch(event_id):
        raise NotFound("unknown event (event ids are 1-128 of A-Z a-z 0-9 _ . : -)")
    view = decision_view(factory, event_id)
    if view is not None:
        if key is not None and not key.may_use(view["policy"]):
            # another policy's event is a 404 exactly like one that does not exist
            raise NotFound(f"unknown event {event_id!r}")
        return view
    order = order_view(factory, event_id)
    if order is None:
        raise NotFound(f"unknown event {event_id!r}")
    return order
