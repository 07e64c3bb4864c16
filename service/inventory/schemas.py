"""HTTP schemas of the inventory domain."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, Field, model_validator

from service.schemas import NAME_PATTERN, EventId, Name, Strict

# [ours] a billion units of one item in one store-day is beyond any shop; the bound keeps every
# sum the KPIs take finite (a sales webhook of 1e308 made them null)
MAX_UNITS = 1e9
Units = Annotated[float, Field(strict=True, ge=0.0, le=MAX_UNITS, allow_inf_nan=False)]
EARLIEST, LATEST = dt.date(1900, 1, 1), dt.date(2199, 12, 31)


def _iso_text(value: Any) -> Any:
    """A date is a "YYYY-MM-DD" string (pydantic alone also takes numbers, as unix seconds)."""
    if not isinstance(value, str | dt.date):
        raise ValueError("a date must be a 'YYYY-MM-DD' string")
    return value


IsoDate = Annotated[dt.date, BeforeValidator(_iso_text), Field(ge=EARLIEST, le=LATEST)]
Planner = Literal["calibrated", "uncalibrated", "heuristic"]


class OrderRequest(Strict):
    item: Name
    store: Name | None = None
    date: IsoDate
    inventory: list[Units] = Field(min_length=1, max_length=60)
    history: list[Units] | None = Field(default=None, max_length=400)
    planner: Planner = "calibrated"
    event_id: EventId | None = None


class OrderResponse(BaseModel):
    event_id: str
    order_quantity: int
    planner: str  # the planner that ordered (the heuristic for an item the model does not know)
    model_version: int | None
    expected: dict[str, Any]
    fallback: str | None = None  # why another planner than the one asked for ordered


class SalesRequest(Strict):
    event_id: EventId
    demand: Units | None = None
    sales: Units | None = None
    waste: Units | None = None
    stockouts: Units | None = None

    @model_validator(mode="after")
    def _demand_or_sales(self) -> SalesRequest:
        if self.demand is None and self.sales is None:
            raise ValueError("give 'demand' (or 'sales' when demand is not observed)")
        return self


class SalesResponse(BaseModel):
    event_id: str
    status: Literal["recorded", "duplicate"]
    demand: float
    sales: float
    waste: float
    stockouts: float


EventPrefix = Annotated[str, Field(min_length=1, max_length=128, pattern=NAME_PATTERN)]


class KpiQuery(Strict):
    """Which outcomes ``GET /inventory/kpis`` sums: days ``start..end`` (inclusive), one store,
    orders whose event id starts with ``event_prefix`` (one replay's run); grouped by planner,
    and by item and/or day when asked (``by_day``: a daily series to plot)."""

    start: IsoDate | None = None
    end: IsoDate | None = None
    store: Name | None = None
    event_prefix: EventPrefix | None = None
    by_item: bool = False
    by_day: bool = False

    @model_validator(mode="after")
    def _ordered(self) -> KpiQuery:
        if self.start is not None and self.end is not None and self.start > self.end:
            raise ValueError("'from' must not be after 'to'")
        return self


class KpiRow(BaseModel):
    item: str | None
    day: dt.date | None = None
    planner: str
    days: int
    shipped: float
    wasted: float
    stockouts: float
    demand: float
    waste_percent: float
    stockout_percent: float
    reward: float
