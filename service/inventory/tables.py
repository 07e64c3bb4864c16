"""Tables of the inventory domain: demand-model versions, orders and their outcomes."""

from __future__ import annotations

from datetime import date, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column

from caldec.service.core.db import Base, BigIntKey, utcnow


class DemandModelRow(Base):
    """A demand forecaster (weights, item scales, per-day-ahead recalibrators) as an npz blob."""

    __tablename__ = "demand_models"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[int] = mapped_column(Integer, unique=True)
    reason: Mapped[str] = mapped_column(String(20))  # trained | refit
    artifact: Mapped[bytes] = mapped_column(LargeBinary)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class OrderRow(Base):
    """One ``/order`` decision, logged before the answer."""

    __tablename__ = "orders"

    id: Mapped[int] = mapped_column(BigIntKey, primary_key=True, autoincrement=True)
    # unique per scope (migration 0009): the store, or "" for orders without one
    # (event_id first: the one index also serves look-ups by the id alone, across stores)
    __table_args__ = (UniqueConstraint("event_id", "scope", name="uq_orders_event_scope"),)
    event_id: Mapped[str] = mapped_column(String(128))
    scope: Mapped[str] = mapped_column(String(100), default="", server_default="")
    item: Mapped[str] = mapped_column(String(100), index=True)
    store: Mapped[str | None] = mapped_column(String(100), nullable=True)
    day: Mapped[date] = mapped_column(Date)
    inventory: Mapped[list[float]] = mapped_column(JSON)
    pipeline: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)  # on their way
    parameters: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)  # the rules
    batch_id: Mapped[str | None] = mapped_column(String(128), nullable=True, index=True)
    planner: Mapped[str] = mapped_column(String(20))
    model_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    forecast: Mapped[dict[str, Any]] = mapped_column(JSON)
    order_quantity: Mapped[int] = mapped_column(Integer)
    expected: Mapped[dict[str, Any]] = mapped_column(JSON)
    is_calibration: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SalesRow(Base):
    """The outcome of an order's day, from the sales webhook."""

    __tablename__ = "sales_outcomes"

    id: Mapped[int] = mapped_column(BigIntKey, primary_key=True, autoincrement=True)
    order_id: Mapped[int] = mapped_column(ForeignKey("orders.id"), unique=True)
    demand: Mapped[float] = mapped_column(Float)
    sales: Mapped[float] = mapped_column(Float)
    waste: Mapped[float] = mapped_column(Float)
    stockouts: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
