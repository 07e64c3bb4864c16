"""``create_app(settings)``: the FastAPI application with its database and background worker."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from models import __version__
from service import health
from service.auth.keys import KeyChecker
from service.bandits.router import router as bandit_router
from service.bandits.runtime import Registry
from service.bandits.scheduler import Scheduler
from service.body_limit import BodySizeLimit
from service.db import make_engine, make_session_factory, session_scope
from service.errors import install_error_handlers
from service.inventory.router import router as inventory_router
from service.inventory.service import InventoryRuntime
from service.inventory.service import load_runtime as load_inventory
from service.inventory.service import refit_if_due as refit_inventory_if_due
from service.json_body import JSONBodies
from service.logs import configure_logging
from service.metrics import RequestTimer
from service.metrics import router as metrics_router
from service.settings import Settings

log = logging.getLogger("caldec")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. The database must already be migrated (``caldec migrate``)."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
        factory = make_session_factory(engine)
        registry = Registry()
        with session_scope(factory) as session:
            registry.load_all(session)
        app.state.engine = engine
        app.state.session_factory = factory
        app.state.registry = registry
        app.state.key_checker = KeyChecker(factory, settings.key_cache_seconds)
        if settings.auth == "open":
            log.warning(
                "auth is OPEN: every endpoint answers without an API key (local development); "
                "set CALDEC_AUTH=keys and create keys with `caldec keys create` in production"
            )
        else:
            log.info("auth: API keys required (%s)", "webhooks signed"
                     if settings.webhook_secret else "webhooks unsigned")
        inventory = InventoryRuntime(settings)
        load_inventory(factory, inventory)
        app.state.inventory = inventory
        scheduler = None
        if settings.scheduler_interval_seconds > 0:
            scheduler = Scheduler(
                factory,
                registry,
                interval=settings.scheduler_interval_seconds,
                sync_interval=settings.sync_interval_seconds,
                snapshot_every=settings.snapshot_every,
                extra_work=lambda: refit_inventory_if_due(factory, inventory),
            )
            scheduler.start()
        try:
            yield
        finally:
            if scheduler is not None:
                scheduler.stop()
            engine.dispose()

    app = FastAPI(
        title="caldec",
        version=__version__,
        description="Contextual bandits with calibrated confidence bounds (CalLinUCB).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    install_error_handlers(app)
    app.add_middleware(RequestTimer)  # innermost, to see the matched route
    app.add_middleware(JSONBodies)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.include_router(health.router)
    app.include_router(metrics_router)
    app.include_router(bandit_router)
    app.include_router(inventory_router)
    return app
