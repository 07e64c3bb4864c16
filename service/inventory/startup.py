"""The inventory domain's part of the app: its router, the served demand model and the
worker's job."""

from __future__ import annotations

import logging
import threading

from fastapi import APIRouter, FastAPI

from caldec.service.core.extras import missing_extra, needs_extra_message
from caldec.service.core.settings import Settings
from caldec.service.core.startup import DomainStart, Shared
from caldec.service.inventory.jobs import InventoryJob
from caldec.service.inventory.router import router
from caldec.service.inventory.runtime import InventoryRuntime, load_demand_model

log = logging.getLogger("caldec")


def routers(settings: Settings) -> list[APIRouter]:
    return [router]


def start(app: FastAPI, shared: Shared) -> DomainStart:
    inventory = InventoryRuntime(shared.settings)
    try:
        load_demand_model(shared.factory, inventory)
    except ModuleNotFoundError as exc:  # a stored demand model, an install without its extra
        if missing_extra(exc) is None:
            raise
        log.warning("the stored demand model is not served: %s", needs_extra_message(exc))
    if inventory.forecaster is None:
        log.info("no demand model yet: /order answers 409 until one is registered (README)")
    else:
        recipe = getattr(inventory.forecaster, "recipe", "paper")
        search = inventory.planner_config.optimizer
        log.info(
            "serving demand model v%s (recipe %s, search %s)", inventory.version, recipe, search
        )
    if inventory.forecaster is not None:  # compile the planner now, not on the first order
        from caldec.models.inventory.policy_search import warm_up

        threading.Thread(target=warm_up, name="caldec-planner-warm-up", daemon=True).start()
    app.state.inventory = inventory
    return DomainStart(jobs=[InventoryJob(shared.factory, inventory, shared.coordination)])
