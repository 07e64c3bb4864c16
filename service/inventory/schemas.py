"""HTTP schemas of the inventory domain."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, Field, model_validator

from caldec.service.core.schemas import NAME_PATTERN, EventId, Name, Strict

# [ours] a billion units of one item in one store-day is beyond any shop; the bound keeps every
# sum the KPIs take finite (a sales webhook of 1e308 made them null)
MAX_UNITS = 1e9
Units = Annotated[float, Field(strict=True, ge=0.0, le=MAX_UNITS, allow_inf_nan=False)]
EARLIEST, LATEST = dt.date(1900, 1, 1), dt.date(2199, 12, 31)
Share = Annotated[float, Field(strict=True, ge=0.0, le=1.0, allow_inf_nan=False)]
Price = Annotated[float, Field(strict=True, gt=0.0, le=1e9, allow_inf_nan=False)]


def _iso_text(value: Any) -> Any:
    """A date is a "YYYY-MM-DD" string (pydantic alone also takes numbers, as unix seconds)."""
    if not isinstance(value, str | dt.date):
        raise ValueError("a date must be a 'YYYY-MM-DD' string")
    return value


IsoDate = Annotated[dt.date, BeforeValidator(_iso_text), Field(ge=EARLIEST, le=LATEST)]
Planner = Literal["calibrated", "uncalibrated", "heuristic"]


MAX_SHELF_LIFE = 60
Count = Annotated[int, Field(strict=True, ge=0, le=int(MAX_UNITS))]
UnitCost = Annotated[float, Field(strict=True, ge=0.0, le=1e6, allow_inf_nan=False)]


class Rules(Strict):
    """Replenishment parameters (``models.inventory.replenishment.Replenishment``); a field left
    out takes the request's value, then the default (the paper's; the shelf life is the
    server's ``CALDEC_INVENTORY_SHELF_LIFE``)."""

    shelf_life: Annotated[int, Field(strict=True, ge=1, le=MAX_SHELF_LIFE)] | None = None
    lead_time: Annotated[int, Field(strict=True, ge=1, le=30)] | None = None
    waste_cost: UnitCost | None = None
    stockout_cost: UnitCost | None = None
    issuing: Literal["random", "fifo"] | None = None
    case_pack: Annotated[int, Field(strict=True, ge=1, le=1_000_000)] | None = None
    min_order: Count | None = None


class ItemState(Strict):
    """One item's shelf: units by days left (1..L), the orders on their way (``pipeline``,
    ``lead_time - 1`` of them, the one arriving tomorrow first) and its sales history."""

    item: Name
    inventory: list[Units] = Field(min_length=1, max_length=MAX_SHELF_LIFE)
    pipeline: list[Units] = Field(default_factory=list, max_length=30)
    history: list[Units] | None = Field(default=None, max_length=400)
    parameters: Rules | None = None
    # known ahead, read by count-gbm demand models (the paper's recipe does not use them): the
    # share of each day ahead on promotion, of the days before, the prices ahead and of the days
    # before (null: not known that day)
    promotion: list[Share] | None = Field(default=None, max_length=30)
    promotion_history: list[Share] | None = Field(default=None, max_length=400)
    price: list[Price] | None = Field(default=None, max_length=30)
    price_history: list[Price | None] | None = Field(default=None, max_length=400)


class OrderRequest(ItemState):
    store: Name | None = None
    date: IsoDate
    planner: Planner = "calibrated"
    event_id: EventId | None = None


class BatchItem(ItemState):
    event_id: EventId | None = None  # default: "{the request's event_id}-{item}"


MAX_BATCH = 1000


def _unique_items(items: list[Any]) -> list[Any]:
    seen: set[str] = set()
    for entry in items:
        if entry.item in seen:
            raise ValueError(f"item {entry.item!r} is listed twice")
        seen.add(entry.item)
    return items


class OrdersRequest(Strict):
    """Every item of one store-day; ``parameters`` apply to every item (an item's own
    ``parameters`` override them field by field)."""

    store: Name | None = None
    date: IsoDate
    planner: Planner = "calibrated"
    event_id: EventId | None = None
    parameters: Rules | None = None
    items: Annotated[list[BatchItem], AfterValidator(_unique_items)] = Field(
        min_length=1, max_length=MAX_BATCH
    )


class WhatIfItem(BatchItem):
    quantity: Count | None = None  # default: the planner's order


class EvaluateRequest(OrdersRequest):
    items: Annotated[list[WhatIfItem], AfterValidator(_unique_items)] = Field(  # type: ignore[assignment]
        min_length=1, max_length=MAX_BATCH
    )


class OrderResponse(BaseModel):
    event_id: str
    item: str | None = None
    order_quantity: int
    planner: str  # the planner that ordered (the heuristic for an item the model does not know)
    model_version: int | None
    expected: dict[str, Any]
    parameters: dict[str, Any] | None = None  # the replenishment rules it ordered under
    fallback: str | None = None  # why another planner than the one asked for ordered


class OrdersResponse(BaseModel):
    event_id: str
    orders: list[OrderResponse]


class CostSummary(BaseModel):
    mean: float
    std: float
    p5: float
    p50: float
    p95: float


class WhatIf(BaseModel):
    """What ordering ``quantity`` today is expected to do over the horizon, the later days
    ordered by the planner's best continuation (``sequence``). ``quantity`` is the requested
    one made feasible (whole case packs, the minimum order)."""

    item: str
    quantity: int
    requested_quantity: int | None = None
    planner: str
    model_version: int | None
    sequence: list[float]
    expected_waste: list[float]  # per day ahead
    expected_stockouts: list[float]
    cost: CostSummary  # the horizon's cost over the demand samples
    demand_mean: list[float]
    parameters: dict[str, Any]
    fallback: str | None = None


class EvaluateResponse(BaseModel):
    evaluations: list[WhatIf]
    logged: bool = False  # a what-if writes nothing


class SalesRequest(Strict):
    """A day's outcome of the order ``event_id``; ``store`` names the order's store (event ids
    are unique per store; ``null``: the order without a store); without it the id is looked up
    among the stores the caller's key may use."""

    event_id: EventId
    store: Name | None = None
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
    """``reward`` is the paper's, ``-(wasted + stockouts)``; ``cost`` weighs them with each
    order's unit costs (the same when they are 1)."""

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
    cost: float
