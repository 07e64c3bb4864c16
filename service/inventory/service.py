"""What the inventory endpoints do: plan an order, record a day's sales, report KPIs.

As for bandits, an order is committed before its answer and an outcome before its 200. The
serving demand model is the newest ``demand_models`` version; ``register_artifact`` stores one
trained by ``caldec inventory train``.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.calibration.split import hash_fraction, in_calibration_set
from models.inventory.demand_model import DemandModelConfig
from models.inventory.features import features_before
from models.inventory.forecaster import DemandForecaster, from_bytes, load, to_bytes
from models.inventory.perishable import step
from models.inventory.planner import PlannerConfig, heuristic_order, plan_order
from service.db import insert_event_row, new_event_id, session_scope
from service.errors import Conflict, InvalidInput, NotFound, ServiceError
from service.inventory.schemas import (
    KpiRow,
    OrderRequest,
    OrderResponse,
    SalesRequest,
    SalesResponse,
)
from service.inventory.tables import DemandModelRow, OrderRow, SalesRow
from service.settings import Settings

SPLIT_NAME = "inventory"
log = logging.getLogger("caldec.inventory")


class NoDemandModel(ServiceError):
    status_code = 409
    type = "no_demand_model"


@dataclass
class InventoryRuntime:
    """The serving demand model; ``lock`` guards swapping it."""

    settings: Settings
    forecaster: DemandForecaster | None = None
    version: int | None = None
    outcomes_since_refit: int = 0  # [ours] counted in memory: a restart starts the count afresh
    logged_at_last_refit: int = 0  # elected learner: the logged count when it last tried
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def planner_config(self) -> PlannerConfig:
        return PlannerConfig(
            n_candidates=self.settings.inventory_candidates,
            n_samples=self.settings.inventory_samples,
            optimizer=self.settings.inventory_optimizer,
        )


def _add_version(
    session: Session, reason: str, forecaster: DemandForecaster, metrics: dict[str, Any]
) -> int:
    """Commit ``forecaster`` as the next demand-model version; returns its number."""
    newest = session.scalar(
        select(DemandModelRow.version).order_by(DemandModelRow.version.desc()).limit(1)
    )
    number = (newest or 0) + 1
    session.add(
        DemandModelRow(
            version=number,
            reason=reason,
            artifact=to_bytes(forecaster),
            config=asdict(forecaster.model.config),
            metrics=metrics,
        )
    )
    session.commit()
    return number


def register_artifact(factory: sessionmaker[Session], path: Path) -> int:
    """Store a trained artifact as the next demand-model version; returns its number."""
    forecaster = load(path)
    with session_scope(factory) as session:
        return _add_version(session, "trained", forecaster, forecaster.metrics)


def load_runtime(factory: sessionmaker[Session], runtime: InventoryRuntime) -> None:
    """Serve the newest stored demand model (registering ``CALDEC_INVENTORY_MODEL`` if none)."""
    with session_scope(factory) as session:
        row = session.scalars(
            select(DemandModelRow).order_by(DemandModelRow.version.desc()).limit(1)
        ).first()
    if row is None and runtime.settings.inventory_model is not None:
        register_artifact(factory, runtime.settings.inventory_model)
        return load_runtime(factory, runtime)
    if row is None:
        return
    forecaster = from_bytes(row.artifact, DemandModelConfig(**row.config), row.metrics)
    with runtime.lock:
        runtime.forecaster, runtime.version = forecaster, row.version


def _seed(event_id: str) -> int:
    return int.from_bytes(hashlib.sha256(f"order:{event_id}".encode()).digest()[:8], "big")


def _forecast(
    runtime: InventoryRuntime, request: OrderRequest, event_id: str
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], list[Any], int]:
    with runtime.lock:
        forecaster, version = runtime.forecaster, runtime.version
    if forecaster is None or version is None:
        raise NoDemandModel(
            "no demand model is loaded: train one with `caldec inventory train` "
            "and set CALDEC_INVENTORY_MODEL"
        )
    items = {str(i): k for k, i in enumerate(forecaster.items)}
    if request.item not in items:
        raise InvalidInput(f"the demand model does not know item {request.item!r}")
    if request.history is None or len(request.history) < 28:
        raise InvalidInput("history must hold at least 28 days of the item's sales, oldest first")
    index = items[request.item]
    x = features_before(
        np.asarray(request.history), pd.Timestamp(request.date), float(forecaster.scale[index])
    )
    mean, std, recal = forecaster.forecast(
        x[None, :],
        np.array([index]),
        seed=_seed(event_id) % 2**31,
        calibrated=request.planner == "calibrated",
    )
    return mean[0], std[0], recal, version


def order(
    factory: sessionmaker[Session], runtime: InventoryRuntime, request: OrderRequest
) -> OrderResponse:
    if len(request.inventory) != runtime.settings.inventory_shelf_life:
        raise InvalidInput(
            f"inventory must list units expiring in 1..L days, "
            f"L = {runtime.settings.inventory_shelf_life}"
        )
    event_id = request.event_id or new_event_id()
    mean, std, recal, version = _forecast(runtime, request, event_id)
    inventory = np.asarray(request.inventory, dtype=np.float64)
    expected: dict[str, Any] = {"demand_mean": mean.tolist(), "demand_std": std.tolist()}
    if request.planner == "heuristic":
        quantity = heuristic_order(inventory, float(mean[0]), float(mean[1]))
    else:
        plan = plan_order(
            inventory,
            mean,
            std,
            np.random.default_rng(_seed(event_id)),
            runtime.planner_config,
            recal,
        )
        quantity = plan.order
        expected.update({"reward": plan.expected_reward, "sequence": plan.sequence.tolist()})
    row = {
        "event_id": event_id,
        "item": request.item,
        "store": request.store,
        "day": request.date,
        "inventory": inventory.tolist(),
        "planner": request.planner,
        "model_version": version,
        "forecast": {"mean": mean.tolist(), "std": std.tolist()},
        "order_quantity": quantity,
        "expected": expected,
        "is_calibration": in_calibration_set(
            SPLIT_NAME, event_id, runtime.settings.inventory_calibration_fraction
        ),
    }
    insert_event_row(factory, OrderRow.__table__, row, event_id)
    return OrderResponse(
        event_id=event_id,
        order_quantity=quantity,
        planner=request.planner,
        model_version=version,
        expected=expected,
    )


def record_sales(
    factory: sessionmaker[Session], request: SalesRequest, runtime: InventoryRuntime | None = None
) -> SalesResponse:
    """Log a day's outcome once. [ours] Unreported waste and stock-outs are derived from the
    logged inventory with expected (proportional) issuing; sales alone stand in for demand."""
    with session_scope(factory) as session:
        order_row = session.scalars(
            select(OrderRow).where(OrderRow.event_id == request.event_id)
        ).first()
        if order_row is None:
            raise NotFound(f"unknown event {request.event_id!r}")
        demand = float(request.demand if request.demand is not None else request.sales or 0.0)
        day = step(np.asarray(order_row.inventory), 0.0, demand, issuing="proportional")
        outcome = {
            "demand": demand,
            "sales": float(request.sales if request.sales is not None else day.sales),
            "waste": float(request.waste if request.waste is not None else day.waste),
            "stockouts": float(
                request.stockouts if request.stockouts is not None else day.stockouts
            ),
        }
        prior = session.scalars(select(SalesRow).where(SalesRow.order_id == order_row.id)).first()
        if prior is not None:
            logged = {k: getattr(prior, k) for k in outcome}
            if logged != outcome:
                raise Conflict(f"event {request.event_id!r} already has outcome {logged}")
            return SalesResponse(event_id=request.event_id, status="duplicate", **logged)
        session.add(SalesRow(order_id=order_row.id, **outcome))
        try:
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict("this outcome was recorded concurrently") from exc
    if runtime is not None:
        with runtime.lock:
            runtime.outcomes_since_refit += 1
    return SalesResponse(event_id=request.event_id, status="recorded", **outcome)


def kpis(factory: sessionmaker[Session], by_item: bool) -> list[KpiRow]:
    """Shipped (units ordered), waste, stock-outs and reward per planner (and item)."""
    with session_scope(factory) as session:
        rows = session.execute(
            select(
                OrderRow.item,
                OrderRow.planner,
                OrderRow.order_quantity,
                SalesRow.demand,
                SalesRow.waste,
                SalesRow.stockouts,
            ).join(SalesRow, SalesRow.order_id == OrderRow.id)
        ).all()
    groups: dict[tuple[str | None, str], list[Any]] = defaultdict(list)
    for row in rows:
        groups[(row.item if by_item else None, row.planner)].append(row)
    out = []
    for (item, planner), members in sorted(
        groups.items(), key=lambda kv: (str(kv[0][0]), kv[0][1])
    ):
        shipped = float(sum(m.order_quantity for m in members))
        wasted = float(sum(m.waste for m in members))
        stockouts = float(sum(m.stockouts for m in members))
        demand = float(sum(m.demand for m in members))
        out.append(
            KpiRow(
                item=item,
                planner=planner,
                days=len(members),
                shipped=shipped,
                wasted=wasted,
                stockouts=stockouts,
                demand=demand,
                waste_percent=100.0 * wasted / shipped if shipped else 0.0,
                stockout_percent=100.0 * stockouts / demand if demand else 0.0,
                reward=-(wasted + stockouts),
            )
        )
    return out


def refit_demand(
    factory: sessionmaker[Session],
    runtime: InventoryRuntime,
    min_points: int = 20,
    eval_fraction: float = 0.25,
) -> dict[str, Any]:
    """Refit the per-day-ahead recalibrators on held-out logged outcomes and swap them in.

    For every held-out order (hashed calibration split) and day ahead ``h``, the PIT of the
    demand later logged for the same item and store on ``day + h`` under the raw forecast made
    then. A hashed quarter of those orders measures the fit; day-ahead recalibrators with fewer
    than ``min_points`` fit points keep the serving one. [ours] Accepted when the mean held-out
    calibration error is no worse than the serving model's.
    """
    from models.calibration.metrics import calibration_error, gaussian_pit
    from models.calibration.recalibrators import IsotonicRecalibrator

    with runtime.lock:
        forecaster, version = runtime.forecaster, runtime.version
        runtime.outcomes_since_refit = 0
    if forecaster is None or version is None:
        raise NoDemandModel("no demand model is loaded")
    with session_scope(factory) as session:
        rows = session.execute(
            select(
                OrderRow.event_id,
                OrderRow.item,
                OrderRow.store,
                OrderRow.day,
                OrderRow.forecast,
                OrderRow.is_calibration,
                SalesRow.demand,
            ).join(SalesRow, SalesRow.order_id == OrderRow.id)
        ).all()
    demand = {(r.item, r.store, r.day): r.demand for r in rows}
    horizon = forecaster.model.config.horizon
    points: list[list[tuple[str, float]]] = [[] for _ in range(horizon)]
    for r in rows:
        if not r.is_calibration:
            continue
        for h in range(horizon):
            later = demand.get((r.item, r.store, r.day + pd.Timedelta(days=h).to_pytimedelta()))
            if later is not None:
                pit = gaussian_pit([r.forecast["mean"][h]], [r.forecast["std"][h]], [later])[0]
                points[h].append((r.event_id, float(pit)))
    serving = list(forecaster.model.recalibrators_)
    candidate = list(serving)
    per_day = []
    for h in range(horizon):
        evaluate = np.array(
            [hash_fraction("eval", SPLIT_NAME, e) < eval_fraction for e, _ in points[h]], dtype=bool
        )
        pit = np.array([p for _, p in points[h]])
        fit_pit, eval_pit = pit[~evaluate], pit[evaluate]
        if fit_pit.size >= min_points and eval_pit.size >= 2:
            candidate[h] = IsotonicRecalibrator().fit(fit_pit)
        if eval_pit.size >= 2:

            def err(r: Any, p: np.ndarray[Any, Any] = eval_pit) -> float:
                return calibration_error(r.transform(p) if r is not None else p)

            per_day.append(
                {
                    "day_ahead": h,
                    "n_fit": int(fit_pit.size),
                    "n_eval": int(eval_pit.size),
                    "raw": err(None),
                    "serving": err(serving[h]),
                    "candidate": err(candidate[h]),
                }
            )
    if not per_day:
        raise Conflict("no held-out outcomes with later demand logged yet")
    before = float(np.mean([d["serving"] for d in per_day]))
    after = float(np.mean([d["candidate"] for d in per_day]))
    metrics: dict[str, Any] = {
        "per_day_ahead": per_day,
        "calibration_error_before": before,
        "calibration_error_after": after,
        "accepted": after <= before,
    }
    if after > before:
        return {"model_version": version, **metrics}
    fresh = from_bytes(to_bytes(forecaster), forecaster.model.config, forecaster.metrics)
    fresh.model.recalibrators_ = candidate
    with runtime.lock, session_scope(factory) as session:
        number = _add_version(session, "refit", fresh, metrics)
        runtime.forecaster, runtime.version = fresh, number
    return {"model_version": number, **metrics}


def sync_version(factory: sessionmaker[Session], runtime: InventoryRuntime) -> None:
    """Serve a newer demand-model version stored by another process (elected followers)."""
    with session_scope(factory) as session:
        newest = session.scalar(
            select(DemandModelRow.version).order_by(DemandModelRow.version.desc()).limit(1)
        )
    if newest is not None and (runtime.version is None or newest > runtime.version):
        load_runtime(factory, runtime)


def outcomes_since_version(factory: sessionmaker[Session], runtime: InventoryRuntime) -> int:
    """Outcomes logged (by any process) since the serving demand model was stored."""
    with session_scope(factory) as session:
        made = session.scalar(
            select(DemandModelRow.created_at).where(DemandModelRow.version == runtime.version)
        )
        if made is None:
            return 0
        return int(
            session.scalar(
                select(func.count()).select_from(SalesRow).where(SalesRow.created_at > made)
            )
            or 0
        )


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
