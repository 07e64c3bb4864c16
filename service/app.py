"""``create_app(settings)``: the FastAPI application with its database and background worker."""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from caldec.models import __version__
from caldec.models.bandits.exploration import warm_up as thompson_warm_up
from caldec.service.auth.keys import KeyChecker
from caldec.service.auth.middleware import Authenticate
from caldec.service.bandits import decision_log
from caldec.service.bandits.evaluation_runner import EvaluationRunner
from caldec.service.bandits.jobs import BanditJob
from caldec.service.bandits.lifecycle_router import router as lifecycle_router
from caldec.service.bandits.log_router import router as log_router
from caldec.service.bandits.pending import router as pending_router
from caldec.service.bandits.router import bench_router
from caldec.service.bandits.router import router as bandit_router
from caldec.service.bandits.runtime import Registry
from caldec.service.bandits.stats import router as stats_router
from caldec.service.core import api_docs, health, openapi, ui
from caldec.service.core.body_limit import BodySizeLimit
from caldec.service.core.connections import quiet_accept_errors
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import make_engine, make_session_factory, session_scope
from caldec.service.core.errors import install_error_handlers
from caldec.service.core.extras import install_extra_handler, missing_extra, needs_extra_message
from caldec.service.core.json_body import JSONBodies
from caldec.service.core.logs import configure_logging
from caldec.service.core.metrics import RequestTimer
from caldec.service.core.metrics import router as metrics_router
from caldec.service.core.settings import Settings
from caldec.service.core.worker import Worker
from caldec.service.events import router as events_router
from caldec.service.inventory.jobs import InventoryJob
from caldec.service.inventory.router import router as inventory_router
from caldec.service.inventory.runtime import InventoryRuntime, load_demand_model

log = logging.getLogger("caldec")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. The database must already be migrated (``caldec migrate``)."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)
    quiet_accept_errors()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(
            settings.database_url,
            sqlite_synchronous=settings.sqlite_synchronous,
            timeout=settings.db_timeout_seconds,
        )
        factory = make_session_factory(engine)
        coordination = Coordination(engine, settings.coordination)
        registry = Registry(
            factory, replay=not coordination.elected, keep_versions=settings.keep_versions
        )
        # start-up replays the log after each policy's newest version: without the requests'
        # timeout (a long replay is not a stalled database)
        loader = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
        try:
            with session_scope(make_session_factory(loader)) as session:
                registry.load_all(session)
        finally:
            loader.dispose()
        app.state.engine = engine
        app.state.session_factory = factory
        app.state.registry = registry
        app.state.coordination = coordination
        committer = decision_log.start(engine, settings, coordination)
        app.state.decision_log = committer
        app.state.key_checker = KeyChecker(factory, settings.key_cache_seconds)
        if settings.auth == "open":
            log.warning(
                "auth is OPEN: every endpoint answers without an API key (local development); "
                "set CALDEC_AUTH=keys and create keys with `caldec keys create` in production"
            )
        else:
            log.info(
                "auth: API keys required (%s)",
                "webhooks signed" if settings.webhook_secret else "webhooks unsigned",
            )
        inventory = InventoryRuntime(settings)
        try:
            load_demand_model(factory, inventory)
        except ModuleNotFoundError as exc:  # a stored demand model, an install without its extra
            if missing_extra(exc) is None:
                raise
            log.warning("the stored demand model is not served: %s", needs_extra_message(exc))
        if inventory.forecaster is not None:  # compile the planner now, not on the first order
            from caldec.models.inventory.policy_search import warm_up

            threading.Thread(target=warm_up, name="caldec-planner-warm-up", daemon=True).start()
        threading.Thread(  # and the exact Thompson probability, not on the first decision
            target=thompson_warm_up, name="caldec-thompson-warm-up", daemon=True
        ).start()
        app.state.inventory = inventory
        worker = Worker(coordination, interval=settings.scheduler_interval_seconds)
        worker.register(
            BanditJob(
                factory, registry, coordination,
                snapshot_every=settings.snapshot_every,
                sync_interval=settings.sync_interval_seconds,
                publish_keep=settings.publish_keep,
                max_blob_bytes=settings.max_blob_bytes,
            )
        )  # fmt: skip
        worker.register(InventoryJob(factory, inventory, coordination))
        if coordination.elected:
            worker.tick()  # take the learner lock now if it is free
        app.state.worker = worker

        # Everything loaded so far (libraries, models) lives as long as the process: keep it out
        # of the garbage collector's full passes, which otherwise stall the event loop for
        # ~150 ms about once a second under load (the p99 of docs/load).
        gc.collect()
        gc.freeze()
        worker.start()
        evaluations = EvaluationRunner(factory, timeout_seconds=settings.evaluation_timeout_seconds)
        app.state.evaluations = evaluations
        evaluations.start()
        try:
            yield
        finally:
            gc.unfreeze()
            evaluations.stop()
            worker.stop()
            if committer is not None:
                committer.stop()
            worker.release()
            engine.dispose()

    app = FastAPI(
        title="caldec",
        version=__version__,
        description="Contextual bandits with calibrated confidence bounds (CalLinUCB).",
        lifespan=lifespan,
        docs_url=None,  # served by service/core/api_docs.py, without a CDN
        redoc_url=None,
    )
    app.state.settings = settings
    openapi.install(app)
    install_error_handlers(app)
    install_extra_handler(app)
    app.add_middleware(RequestTimer)  # innermost, to see the matched route
    app.add_middleware(JSONBodies)
    app.add_middleware(
        BodySizeLimit,
        max_bytes=settings.max_body_bytes,
        timeout=settings.body_timeout_seconds,
    )
    app.add_middleware(Authenticate)  # outermost: no key, no body read
    app.include_router(health.router)
    app.include_router(api_docs.router)
    app.include_router(metrics_router)
    app.include_router(bandit_router)
    app.include_router(log_router)
    app.include_router(lifecycle_router)
    app.include_router(events_router)
    app.include_router(stats_router)
    app.include_router(pending_router)
    app.include_router(ui.router)
    app.include_router(inventory_router)
    if settings.bench_endpoints:
        app.include_router(bench_router)
    return app


def create_elected_app() -> FastAPI:
    """The app of one of ``caldec serve --workers N``'s processes: the settings from the
    environment, in elected mode (one learner among the workers)."""
    return create_app(Settings(coordination="elected"))
