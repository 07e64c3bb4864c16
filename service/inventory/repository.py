"""Database access of the inventory domain: every query the inventory service makes lives here."""

from __future__ import annotations

import datetime as dt
from collections.abc import Collection, Sequence
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from sqlalchemy import func, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.db import insert_event_row, session_scope
from caldec.service.core.errors import Conflict
from caldec.service.inventory.schemas import KpiQuery
from caldec.service.inventory.tables import DemandModelRow, OrderRow, SalesRow

if TYPE_CHECKING:
    from caldec.models.inventory.count_forecaster import CountForecaster
    from caldec.models.inventory.forecaster import DemandForecaster


def newest_version_number(session: Session) -> int | None:
    return session.scalar(
        select(DemandModelRow.version).order_by(DemandModelRow.version.desc()).limit(1)
    )


def newest_version(session: Session) -> DemandModelRow | None:
    return session.scalars(
        select(DemandModelRow).order_by(DemandModelRow.version.desc()).limit(1)
    ).first()


def add_version(
    session: Session,
    reason: str,
    forecaster: DemandForecaster | CountForecaster,
    metrics: dict[str, Any],
) -> int:
    """Commit ``forecaster`` as the next demand-model version; returns its number. A count-gbm
    model's configuration names its recipe (``runtime.forecaster_from_row``)."""
    from caldec.models.inventory.count_forecaster import CountForecaster

    if isinstance(forecaster, CountForecaster):
        from caldec.models.inventory.count_artifact import to_bytes as count_to_bytes

        artifact = count_to_bytes(forecaster)
        config = {**asdict(forecaster.config), "recipe": forecaster.recipe}
    else:
        from caldec.models.inventory.forecaster import to_bytes  # the planner's modules

        artifact, config = to_bytes(forecaster), asdict(forecaster.model.config)
    number = (newest_version_number(session) or 0) + 1
    session.add(
        DemandModelRow(
            version=number, reason=reason, artifact=artifact, config=config, metrics=metrics
        )
    )
    session.commit()
    return number


def insert_order(factory: sessionmaker[Session], row: dict[str, Any]) -> None:
    """Commit one order (Core insert); a taken ``event_id`` is a 409 and writes nothing."""
    insert_event_row(factory, OrderRow.__table__, row, row["event_id"])


def insert_orders(factory: sessionmaker[Session], rows: Sequence[dict[str, Any]]) -> None:
    """Commit a batch of orders (of one scope) in one transaction: all of them, or (an event id
    taken in that scope) none, a 409 that names the taken ids."""
    if len(rows) == 1:
        return insert_order(factory, rows[0])
    ids = [row["event_id"] for row in rows]
    scopes = {row["scope"] for row in rows}
    with session_scope(factory) as session:
        taken = session.scalars(
            select(OrderRow.event_id).where(OrderRow.scope.in_(scopes), OrderRow.event_id.in_(ids))
        ).all()
        if taken:
            raise Conflict(f"event_id(s) already used: {', '.join(sorted(taken)[:10])}")
        try:
            session.execute(insert(OrderRow), list(rows))
            session.commit()
        except IntegrityError as exc:  # taken by a concurrent request
            session.rollback()
            raise Conflict("an event_id of this batch was used concurrently") from exc


def order_in_scope(session: Session, scope: str, event_id: str) -> OrderRow | None:
    """The order ``event_id`` of one scope (a store, or ``""``)."""
    return session.scalars(
        select(OrderRow).where(OrderRow.scope == scope, OrderRow.event_id == event_id)
    ).first()


def orders_by_event(
    session: Session, event_id: str, scopes: Collection[str] | None, limit: int
) -> Sequence[OrderRow]:
    """The orders with id ``event_id`` in ``scopes`` (``None``: any), at most ``limit``."""
    statement = select(OrderRow).where(OrderRow.event_id == event_id)
    if scopes is not None:
        statement = statement.where(OrderRow.scope.in_(sorted(scopes)))
    return session.scalars(statement.order_by(OrderRow.scope).limit(limit)).all()


def outcome_of(session: Session, order_id: int) -> SalesRow | None:
    return session.scalars(select(SalesRow).where(SalesRow.order_id == order_id)).first()


def add_outcome(session: Session, order_id: int, outcome: dict[str, float]) -> None:
    """Stage an order's outcome; the caller commits (and maps a concurrent duplicate)."""
    session.add(SalesRow(order_id=order_id, **outcome))


def kpi_rows(
    session: Session, query: KpiQuery, scopes: Collection[str] | None = None
) -> Sequence[Any]:
    """The orders with an outcome that ``query`` selects (within ``scopes``, ``None``: any):
    item, day, planner, quantity, demand, waste, stock-outs and the rules (unit costs) the
    order was planned under."""
    statement = select(
        OrderRow.item,
        OrderRow.day,
        OrderRow.planner,
        OrderRow.order_quantity,
        SalesRow.demand,
        SalesRow.waste,
        SalesRow.stockouts,
        OrderRow.parameters,
    ).join(SalesRow, SalesRow.order_id == OrderRow.id)
    if query.start is not None:
        statement = statement.where(OrderRow.day >= query.start)
    if query.end is not None:
        statement = statement.where(OrderRow.day <= query.end)
    if query.store is not None:
        statement = statement.where(OrderRow.store == query.store)
    if scopes is not None:
        statement = statement.where(OrderRow.scope.in_(sorted(scopes)))
    if query.event_prefix is not None:
        # substr, not LIKE: case-sensitive on SQLite too, and no wildcards to escape
        prefix = query.event_prefix
        statement = statement.where(func.substr(OrderRow.event_id, 1, len(prefix)) == prefix)
    return session.execute(statement).all()


def forecasts_with_demand(session: Session) -> Sequence[Any]:
    """Every order with an outcome: its event, item, store, day, logged forecast, calibration
    flag and the demand logged for it (in the database's order, as the refit has read them)."""
    return session.execute(
        select(
            OrderRow.event_id,
            OrderRow.item,
            OrderRow.store,
            OrderRow.day,
            OrderRow.forecast,
            OrderRow.is_calibration,
            SalesRow.demand,
            OrderRow.model_version,
        ).join(SalesRow, SalesRow.order_id == OrderRow.id)
    ).all()


def lineage_start(session: Session, version: int) -> int:
    """The trained version that ``version`` descends from by refits (refits only swap the
    recalibrators: the forecasts of every version since then are of one kind)."""
    trained = session.scalar(
        select(func.max(DemandModelRow.version)).where(
            DemandModelRow.reason == "trained", DemandModelRow.version <= version
        )
    )
    return int(trained) if trained is not None else version


def outcomes_since(session: Session, version: int | None) -> int:
    """Outcomes logged (by any process) after demand-model ``version`` was stored (0 when that
    version is not stored)."""
    made = session.scalar(
        select(DemandModelRow.created_at).where(DemandModelRow.version == version)
    )
    if made is None:
        return 0
    return int(
        session.scalar(select(func.count()).select_from(SalesRow).where(SalesRow.created_at > made))
        or 0
    )


def logged_demand(
    session: Session, items: Sequence[str], store: str | None, before: dt.date, days: int
) -> dict[str, dict[dt.date, float]]:
    """Per item, the demand logged for it (in ``store``) on each of the ``days`` days before
    ``before``; where several orders of one day have an outcome, the newest outcome counts."""
    where_store = OrderRow.store.is_(None) if store is None else OrderRow.store == store
    rows = session.execute(
        select(OrderRow.item, OrderRow.day, SalesRow.demand)
        .join(SalesRow, SalesRow.order_id == OrderRow.id)
        .where(
            OrderRow.item.in_(list(items)),
            where_store,
            OrderRow.day >= before - dt.timedelta(days=days),
            OrderRow.day < before,
        )
        .order_by(SalesRow.id)
    ).all()
    out: dict[str, dict[dt.date, float]] = {item: {} for item in items}
    for item, day, demand in rows:
        out[item][day] = float(demand)
    return out
