"""The demand model's refit: read the logged orders and outcomes, refit the per-day-ahead
recalibrators (``models.inventory.recalibration``), and store and serve an accepted candidate;
``refit_if_due`` is the server worker's periodic pass (``service/inventory/jobs.py``)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from caldec.models.inventory.forecaster import DemandForecaster, from_bytes, to_bytes
from caldec.models.inventory.recalibration import (
    LoggedOrder,
    RefitConfig,
    RefitNotPossible,
    refit_recalibrators,
)
from caldec.service.core.db import session_scope
from caldec.service.core.errors import Conflict
from caldec.service.inventory import repository
from caldec.service.inventory.runtime import InventoryRuntime, NoDemandModel, sync_version

log = logging.getLogger("caldec.inventory")


def _logged_orders(factory: sessionmaker[Session], version: int) -> list[LoggedOrder]:
    """Every order with an outcome (their demand is every later day's); only the calibration
    orders that the serving model's lineage forecast are calibration points: another trained
    model's forecasts are of another kind (an older artifact logged MC dropout's raw std, a
    newer one its variance-scaled std)."""
    with session_scope(factory) as session:
        rows = repository.forecasts_with_demand(session)
        start = repository.lineage_start(session, version)
    return [
        LoggedOrder(
            event_id=r.event_id,
            item=r.item,
            store=r.store,
            day=r.day,
            mean=r.forecast["mean"],
            # a count-gbm order (another lineage) is no calibration point, only a later demand
            std=r.forecast.get("std", r.forecast["mean"]),
            is_calibration=bool(
                r.is_calibration
                and "std" in r.forecast
                and r.model_version is not None
                and r.model_version >= start
            ),
            demand=r.demand,
        )
        for r in rows
    ]


def refit_demand(
    factory: sessionmaker[Session],
    runtime: InventoryRuntime,
    min_points: int = 20,
    eval_fraction: float = 0.25,
) -> dict[str, Any]:
    """Refit the per-day-ahead recalibrators on held-out logged outcomes and swap them in.

    What is fit on what, and the acceptance rule: ``models.inventory.recalibration``. An
    accepted candidate is stored as the next version and served; the answer is its metrics
    with the serving ``model_version``.
    """
    with runtime.lock:
        forecaster, version = runtime.forecaster, runtime.version
        runtime.outcomes_since_refit = 0
    if forecaster is None or version is None:
        raise NoDemandModel("no demand model is loaded")
    if not isinstance(forecaster, DemandForecaster):
        return _refit_count(factory, runtime, forecaster, version)
    config = RefitConfig(min_points=min_points, eval_fraction=eval_fraction)
    try:
        outcome = refit_recalibrators(
            _logged_orders(factory, version), forecaster.model.recalibrators_, config
        )
    except RefitNotPossible as exc:
        raise Conflict(str(exc)) from exc
    if not outcome.accepted:
        return {"model_version": version, **outcome.metrics}
    fresh = from_bytes(to_bytes(forecaster), forecaster.model.config, forecaster.metrics)
    fresh.model.recalibrators_ = outcome.recalibrators
    with runtime.lock, session_scope(factory) as session:
        stored = dict(outcome.metrics)
        if "calendar" in forecaster.metrics:  # a refit keeps the model's calendar
            stored["calendar"] = forecaster.metrics["calendar"]
        number = repository.add_version(session, "refit", fresh, stored)
        runtime.forecaster, runtime.version = fresh, number
    return {"model_version": number, **outcome.metrics}


def _refit_count(
    factory: sessionmaker[Session], runtime: InventoryRuntime, model: Any, version: int
) -> dict[str, Any]:
    """A count-gbm model's refit (``models.inventory.count_refit``): every logged outcome of its
    lineage, on a rolling window."""
    from caldec.models.inventory.count_refit import LoggedCount, refit_count_recalibrators

    with session_scope(factory) as session:
        rows = repository.forecasts_with_demand(session)
        start = repository.lineage_start(session, version)
    orders = [
        LoggedCount(r.event_id, r.item, r.store, r.day, r.forecast["mean"], r.forecast["size"],
                    r.demand)
        for r in rows
        if r.model_version is not None and r.model_version >= start
        and r.forecast.get("family") == "negbin"
    ]  # fmt: skip
    try:
        outcome = refit_count_recalibrators(orders, model.recalibrators)
    except RefitNotPossible as exc:
        raise Conflict(str(exc)) from exc
    if not outcome.accepted:
        return {"model_version": version, **outcome.metrics}
    fresh = replace(model, recalibrators=outcome.recalibrators)
    with runtime.lock, session_scope(factory) as session:
        stored = dict(outcome.metrics)
        if "calendar" in model.metrics:
            stored["calendar"] = model.metrics["calendar"]
        fresh.metrics = stored
        number = repository.add_version(session, "refit", fresh, stored)
        runtime.forecaster, runtime.version = fresh, number
    return {"model_version": number, **outcome.metrics}


def outcomes_since_version(factory: sessionmaker[Session], runtime: InventoryRuntime) -> int:
    """Outcomes logged (by any process) since the serving demand model was stored."""
    with session_scope(factory) as session:
        return repository.outcomes_since(session, runtime.version)


def refit_if_due(
    factory: sessionmaker[Session], runtime: InventoryRuntime, *, count_logged: bool = False
) -> None:
    """The server worker's periodic demand refit: after ``inventory_refit_every_n`` outcomes
    (counted by this process, or with ``count_logged`` in the log, for an elected learner).
    A failed refit is logged and leaves the serving model as it was."""
    every = runtime.settings.inventory_refit_every_n
    if every <= 0 or runtime.forecaster is None:
        return
    if count_logged:
        sync_version(factory, runtime)
        logged = outcomes_since_version(factory, runtime)
        if logged < runtime.logged_at_last_refit:  # a new version: count from it
            runtime.logged_at_last_refit = 0
        runtime.outcomes_since_refit = logged - runtime.logged_at_last_refit
        if runtime.outcomes_since_refit >= every:
            runtime.logged_at_last_refit = logged
    if runtime.outcomes_since_refit < every:
        return
    try:
        result = refit_demand(factory, runtime)
        log.info("demand refit: %s", {k: v for k, v in result.items() if k != "per_day_ahead"})
    except Exception:
        log.exception("demand refit failed; the serving model is unchanged")
