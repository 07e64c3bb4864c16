"""The serving demand model: the newest ``demand_models`` version, loaded, synced and swapped.

``register_artifact`` stores a forecaster trained by ``caldec inventory train`` as the next
version; ``load_demand_model`` serves the newest one (registering ``CALDEC_INVENTORY_MODEL`` when
none is stored); ``sync_version`` follows versions another process stored.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.db import session_scope
from caldec.service.core.errors import ServiceError
from caldec.service.core.settings import Settings
from caldec.service.inventory import repository

if TYPE_CHECKING:  # the planner's modules load with the first demand model (README, "Install")
    from caldec.models.inventory.count_forecaster import CountForecaster
    from caldec.models.inventory.forecaster import DemandForecaster
    from caldec.models.inventory.planner import PlannerConfig

    Forecaster = DemandForecaster | CountForecaster

COUNT_RECIPE = "count-gbm"  # models.inventory.count_forecaster.RECIPE


class NoDemandModel(ServiceError):
    status_code = 409
    type = "no_demand_model"


@dataclass
class InventoryRuntime:
    """The serving demand model; ``lock`` guards swapping it."""

    settings: Settings
    forecaster: Forecaster | None = None
    version: int | None = None
    outcomes_since_refit: int = 0  # [ours] counted in memory: a restart starts the count afresh
    logged_at_last_refit: int = 0  # elected learner: the logged count when it last tried
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def planner_config(self) -> PlannerConfig:
        """The planner's settings for the model serving now (``planner_config_for``)."""
        with self.lock:
            recipe = getattr(self.forecaster, "recipe", None)
        return self.planner_config_for(recipe == COUNT_RECIPE)

    def planner_config_for(self, count_model: bool) -> PlannerConfig:
        """The planner's settings; ``auto`` is the count recipe's ``combined`` search for a
        count-gbm model, else the paper's random shooting (docs/table2/count)."""
        from caldec.models.inventory.planner import PlannerConfig

        optimizer = self.settings.inventory_optimizer
        if optimizer == "auto":
            optimizer = "combined" if count_model else "random_shooting"
        return PlannerConfig(
            n_candidates=self.settings.inventory_candidates,
            n_samples=self.settings.inventory_samples,
            optimizer=optimizer,
        )

    def serving(self, missing: str) -> tuple[Forecaster, int]:
        """The serving forecaster and its version; ``NoDemandModel(missing)`` when none."""
        with self.lock:
            forecaster, version = self.forecaster, self.version
        if forecaster is None or version is None:
            raise NoDemandModel(missing)
        return forecaster, version


def register_artifact(factory: sessionmaker[Session], path: Path) -> int:
    """Store a trained artifact as the next demand-model version; returns its number."""
    import json

    meta = path.with_suffix(".json")
    recipe = json.loads(meta.read_text()).get("recipe") if meta.is_file() else None
    forecaster: Forecaster
    if recipe == COUNT_RECIPE:
        from caldec.models.inventory.count_artifact import load as load_count

        forecaster = load_count(path)
    else:
        from caldec.models.inventory.forecaster import load

        forecaster = load(path)
    with session_scope(factory) as session:
        return repository.add_version(session, "trained", forecaster, forecaster.metrics)


def load_demand_model(factory: sessionmaker[Session], runtime: InventoryRuntime) -> None:
    """Serve the newest stored demand model (registering ``CALDEC_INVENTORY_MODEL`` if none)."""
    with session_scope(factory) as session:
        row = repository.newest_version(session)
    if row is None and runtime.settings.inventory_model is not None:
        register_artifact(factory, runtime.settings.inventory_model)
        return load_demand_model(factory, runtime)
    if row is None:
        return
    forecaster = forecaster_from_row(row.artifact, row.config, row.metrics)
    with runtime.lock:
        runtime.forecaster, runtime.version = forecaster, row.version


def forecaster_from_row(
    artifact: bytes, config: dict[str, Any], metrics: dict[str, Any]
) -> Forecaster:
    """A stored version's forecaster, of the recipe its configuration names (the paper's MC
    dropout when it names none)."""
    settings = {k: v for k, v in config.items() if k != "recipe"}
    if config.get("recipe") == COUNT_RECIPE:
        from caldec.models.inventory.count_artifact import from_bytes as count_from_bytes
        from caldec.models.inventory.count_forecaster import config_from

        return count_from_bytes(artifact, config_from(settings), metrics)
    from caldec.models.inventory.demand_model import DemandModelConfig  # torch, only with a model
    from caldec.models.inventory.forecaster import from_bytes

    return from_bytes(artifact, DemandModelConfig(**settings), metrics)


def sync_version(factory: sessionmaker[Session], runtime: InventoryRuntime) -> None:
    """Serve a newer demand-model version stored by another process (elected followers)."""
    with session_scope(factory) as session:
        newest = repository.newest_version_number(session)
    if newest is not None and (runtime.version is None or newest > runtime.version):
        load_demand_model(factory, runtime)
