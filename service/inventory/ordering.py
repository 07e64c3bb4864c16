"""Planning orders: one item (``POST /order``), every item of a store-day in one vectorised
pass (``POST /orders``) and what-ifs that log nothing (``POST /orders/evaluate``).

Checks come in one order, the same for one item or a batch: each item's state against its
replenishment rules (422), a serving model (409), the model's calendar (422), then each item's
history (422). Orders are committed before their answer, a batch in one transaction.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.errors import ModelInputError
from caldec.models.events import event_seed
from caldec.models.inventory.features import features_before
from caldec.models.inventory.forecaster import DemandForecaster
from caldec.models.inventory.planner import (
    ItemToPlan,
    PlannerConfig,
    demand_moments,
    heuristic_order,
    plan_orders,
)
from caldec.models.inventory.recalibration import is_calibration_order
from caldec.models.inventory.replenishment import Replenishment
from caldec.models.types import FloatArray
from caldec.service.core.errors import InvalidInput, ServiceError
from caldec.service.inventory.access import scope_of
from caldec.service.inventory.history import FALLBACK_DAYS, MIN_HISTORY, logged_histories
from caldec.service.inventory.runtime import InventoryRuntime
from caldec.service.inventory.schemas import MAX_UNITS, ItemState, Rules

log = logging.getLogger("caldec.inventory")


class PlanningFailed(ServiceError):
    """A failure of the server's own forecast or planner: a logged 500 with its cause, never a
    422 that blames the caller."""

    status_code = 500
    type = "planning_failed"


@contextmanager
def _internal(items: Sequence[str], what: str) -> Iterator[None]:
    """A ``ModelInputError`` inside is the server's own forecast or state, not the request's:
    logged with its traceback, answered as ``PlanningFailed``."""
    try:
        yield
    except ModelInputError as exc:
        named = ", ".join(repr(i) for i in items[:5]) + (" ..." if len(items) > 5 else "")
        log.exception("%s failed for item(s) %s: %s", what, named, exc)
        raise PlanningFailed(
            f"planning the order of item(s) {named} failed inside the server ({what}; logged); "
            "the request itself is valid"
        ) from exc


@dataclass
class Entry:
    """One item to order for, its state checked against its rules."""

    item: str
    inventory: FloatArray
    pipeline: FloatArray
    history: list[float] | None
    event_id: str
    rules: Replenishment
    quantity: int | None = None  # a what-if's quantity
    known: ItemState | None = None  # what the request knows ahead (count-gbm models read it)


@dataclass
class Prepared:
    """An entry with its forecast: the Gaussian ``N(loc, scale^2)`` per day ahead and the
    recalibrators to sample it with, or (``fallback``) the heuristic's recent mean."""

    entry: Entry
    loc: FloatArray
    scale: FloatArray
    mean: FloatArray  # the demand reported: the censored Gaussian's, or the recent mean
    std: FloatArray
    recal: list[Any]
    fallback: str | None = None
    logged_scale: FloatArray | None = None  # the std logged for the refit (default: scale)
    # a count-gbm model's: its demand scenarios (S, H), and the forecast logged for the refit
    samples: FloatArray | None = None
    logged: dict[str, Any] | None = None
    planned_size: list[float | None] | None = None  # the negative binomial planned on


@dataclass
class Decision:
    prepared: Prepared
    planner: str
    quantity: int
    expected: dict[str, Any]


def resolve_rules(runtime: InventoryRuntime, *layers: Rules | None) -> Replenishment:
    """The server's defaults, then each layer's fields that were given (request, then item)."""
    values: dict[str, Any] = {"shelf_life": runtime.settings.inventory_shelf_life}
    for layer in layers:
        if layer is not None:
            values.update(layer.model_dump(exclude_none=True))
    try:
        return Replenishment(**values)
    except ModelInputError as exc:
        raise InvalidInput(f"parameters: {exc}") from exc


def entry_of(
    runtime: InventoryRuntime,
    state: ItemState,
    event_id: str,
    request_rules: Rules | None = None,
    quantity: int | None = None,
) -> Entry:
    rules = resolve_rules(runtime, request_rules, state.parameters)
    where = f"item {state.item!r}: "
    if len(state.inventory) != rules.shelf_life:
        raise InvalidInput(
            f"{where}inventory must list units expiring in 1..L days, L = {rules.shelf_life}"
        )
    if len(state.pipeline) != rules.pipeline_length:
        raise InvalidInput(
            f"{where}pipeline must list the {rules.pipeline_length} orders on their way "
            f"(lead time {rules.lead_time} days), the one arriving tomorrow first"
        )
    horizon = runtime.planner_config.horizon
    if rules.lead_time >= horizon:
        raise InvalidInput(
            f"{where}a lead time of {rules.lead_time} days leaves the order off the shelf for "
            f"the whole {horizon}-day horizon (at most {horizon - 1})"
        )
    return Entry(
        state.item,
        np.asarray(state.inventory, dtype=np.float64),
        np.asarray(state.pipeline, dtype=np.float64),
        state.history,
        event_id,
        rules,
        quantity,
        state,
    )


def _serving(runtime: InventoryRuntime, date: dt.date) -> tuple[Any, int]:
    forecaster, version = runtime.serving(
        "no demand model is loaded: train one with `caldec inventory train` "
        "and set CALDEC_INVENTORY_MODEL"
    )
    last = forecaster.calendar.last_training_day
    if date <= last:
        raise InvalidInput(
            f"the demand model was trained on days up to {last}: an order for {date} "
            "would be forecast from its own training data (train another model with "
            "`caldec inventory train --train-end ...`)"
        )
    return forecaster, version


def prepare(
    factory: Any,
    runtime: InventoryRuntime,
    entries: Sequence[Entry],
    date: dt.date,
    store: str | None,
    calibrated: bool,
    forecast_seed: int,
) -> tuple[list[Prepared], int]:
    """Forecast every entry in one pass of the demand model; returns them and its version."""
    forecaster, version = _serving(runtime, date)
    series = forecaster.series_index()
    by_store = forecaster.stores is not None
    if by_store and store is None:
        raise InvalidInput(
            "the demand model forecasts each store's series (trained with --by store): "
            "name the store"
        )
    index = {
        e.item: series[key]
        for e in entries
        if (key := (store if by_store else None, e.item)) in series
    }
    histories = _histories(factory, entries, index, store, date)
    if not isinstance(forecaster, DemandForecaster):  # a count-gbm model
        from caldec.service.inventory.count_ordering import count_prepared

        n_samples = runtime.planner_config.n_samples
        prepared = count_prepared(
            forecaster, entries, histories, index, date, store, calibrated, n_samples
        )
        return prepared, version
    horizon = forecaster.model.config.horizon
    known = [k for k, e in enumerate(entries) if e.item in index]
    out: list[Prepared | None] = [None] * len(entries)
    if known:
        rows = np.array([index[entries[k].item] for k in known])
        x = np.stack(
            [
                features_before(
                    np.asarray(histories[k]), pd.Timestamp(date), float(forecaster.scale[row])
                )
                for k, row in zip(known, rows, strict=True)
            ]
        )
        vs = forecaster.variance_scale[None, :]
        with _internal([entries[k].item for k in known], "the forecast"):
            loc, scale, recal = forecaster.forecast(
                x, rows, seed=forecast_seed % 2**31, calibrated=calibrated
            )
            # the demand reported (and the heuristic's E[D]): MC dropout's own Gaussian,
            # censored at 0, whichever planner; the calibrated planner samples the
            # variance-scaled one through its recalibrators
            mean, std = demand_moments(loc, scale / vs if calibrated else scale)
        # the refit's PITs are always of the Gaussian the recalibrators apply to (the variance-
        # scaled one), whichever planner ordered
        base = scale if calibrated else scale * vs
        for j, k in enumerate(known):
            out[k] = Prepared(entries[k], loc[j], scale[j], mean[j], std[j], recal, None, base[j])
    return fill_fallbacks(out, entries, histories, horizon, store if by_store else None), version


def _histories(
    factory: Any, entries: Sequence[Entry], index: dict[str, int], store: str | None, date: dt.date
) -> list[Sequence[float]]:
    """Each entry's sales history: the one it came with, else the logged one; 422 where one
    is shorter than the forecast (or, for an item the model does not know, the heuristic)
    needs."""
    needs = [MIN_HISTORY if e.item in index else FALLBACK_DAYS for e in entries]
    wanted = [(e.item, n) for e, n in zip(entries, needs, strict=True) if e.history is None]
    filled = logged_histories(factory, wanted, store, date)
    histories: list[Sequence[float]] = [
        e.history if e.history is not None else filled[e.item] for e in entries
    ]
    for entry, history, needed in zip(entries, histories, needs, strict=True):
        if len(history) < needed:
            raise InvalidInput(
                f"item {entry.item!r}: history must hold at least {needed} days of the item's "
                "sales, oldest first"
                + (
                    ""
                    if entry.item in index
                    else " (the demand model does not know the item; "
                    "the heuristic it falls back to needs them)"
                )  # fmt: skip
            )
    return histories


def fill_fallbacks(
    out: list[Prepared | None],
    entries: Sequence[Entry],
    histories: Sequence[Sequence[float]],
    horizon: int,
    store: str | None,
) -> list[Prepared]:
    """The entries the demand model does not know: the heuristic on their recent mean."""
    for k, entry in enumerate(entries):
        if out[k] is None:
            recent = np.asarray(histories[k][-FALLBACK_DAYS:], dtype=np.float64)
            m, s = np.full(horizon, recent.mean()), np.full(horizon, recent.std())
            where = f" in store {store!r}" if store is not None else ""
            reason = (
                f"the demand model does not know item {entry.item!r}{where}: ordered by the "
                f"1.5 x E[D] heuristic with E[D] the mean of its last {FALLBACK_DAYS} days"
            )
            out[k] = Prepared(entry, m, s, m, s, [None] * horizon, reason)
    return [p for p in out if p is not None]


def expected_of(p: Prepared) -> dict[str, Any]:
    expected: dict[str, Any] = {
        "demand_mean": p.mean.tolist(),
        "demand_std": p.std.tolist(),
        "demand_loc": p.loc.tolist(),
        "demand_scale": p.scale.tolist(),
    }
    if p.fallback is not None:
        expected["fallback"] = p.fallback
    if p.planned_size is not None:
        expected["demand_size"] = p.planned_size
    return expected


def item_to_plan(p: Prepared) -> ItemToPlan:
    """The planner's problem for ``p``, with the generator its event id seeds (a count-gbm
    model's scenarios come drawn, from a generator of their own: ``count_ordering``)."""
    e = p.entry
    rng = np.random.default_rng(event_seed("order", e.event_id))
    return ItemToPlan(e.inventory, p.loc, p.scale, rng, p.recal, e.rules, e.pipeline, p.samples)


def planner_config(runtime: InventoryRuntime, prepared: Sequence[Prepared]) -> PlannerConfig:
    """The planner's settings for ``prepared``, by the model that forecast them (a count-gbm
    model's entries carry their scenarios), not by whichever serves now."""
    return runtime.planner_config_for(any(p.samples is not None for p in prepared))


def decide(runtime: InventoryRuntime, prepared: Sequence[Prepared], planner: str) -> list[Decision]:
    """The orders: the heuristic's for the heuristic and for items the model does not know,
    the MPC planner's for the rest, all of those in one vectorised call."""
    decisions: list[Decision | None] = [None] * len(prepared)
    mpc = []
    for k, p in enumerate(prepared):
        if planner == "heuristic" or p.fallback is not None:
            e = p.entry
            with _internal([e.item], "the heuristic"):
                quantity = heuristic_order(e.inventory, p.mean, 1.5, e.rules, e.pipeline)
            decisions[k] = Decision(p, "heuristic", quantity, expected_of(p))
        else:
            mpc.append(k)
    if mpc:
        with _internal([prepared[k].entry.item for k in mpc], f"the {planner} planner"):
            plans = plan_orders(
                [item_to_plan(prepared[k]) for k in mpc], planner_config(runtime, prepared)
            )
        for k, plan in zip(mpc, plans, strict=True):
            expected = expected_of(prepared[k])
            expected.update({"reward": plan.expected_reward, "sequence": plan.sequence.tolist()})
            decisions[k] = Decision(prepared[k], planner, plan.order, expected)
    out = [d for d in decisions if d is not None]
    for d in out:
        within_bound(d.prepared.entry.item, d.quantity)
    return out


def within_bound(item: str, quantity: float) -> None:
    """422 for an order above ``MAX_UNITS`` (README, "Hostile input"): a state or history that
    asks for one is beyond any shop, and such an order is neither logged nor answered."""
    if quantity > MAX_UNITS:
        raise InvalidInput(
            f"item {item!r}: the order would be {quantity:.0f} units, more than the "
            f"{int(MAX_UNITS):,} units one order may be; check the inventory, pipeline and history "
            "sent"
        )


def order_row(
    d: Decision,
    date: dt.date,
    store: str | None,
    version: int,
    calibration_fraction: float,
    batch_id: str | None,
) -> dict[str, Any]:
    """The ``orders`` row of a decision. The forecast logged is the network's Gaussian with the
    std the recalibrators apply to (the refit's PIT); a fallback's is not the model's, never a
    calibration point."""
    p, e = d.prepared, d.prepared.entry
    model = p.fallback is None
    return {
        "event_id": e.event_id,
        "scope": scope_of(store),  # event ids are unique per scope (service/inventory/access.py)
        "item": e.item,
        "store": store,
        "day": date,
        "inventory": e.inventory.tolist(),
        "pipeline": e.pipeline.tolist(),
        "parameters": asdict(e.rules),
        "batch_id": batch_id,
        "planner": d.planner,
        "model_version": version if model else None,
        "forecast": p.logged
        if p.logged is not None
        else {
            "mean": p.loc.tolist(),
            "std": (p.scale if p.logged_scale is None else p.logged_scale).tolist(),
        },
        "order_quantity": d.quantity,
        "expected": d.expected,
        "is_calibration": model and is_calibration_order(e.event_id, calibration_fraction),
    }
