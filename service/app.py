"""``create_app(settings)``: the FastAPI application with its database and background worker."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from caldec import __version__
from caldec.service.auth import startup as auth
from caldec.service.auth.middleware import Authenticate
from caldec.service.bandits import startup as bandits
from caldec.service.core import api_docs, health, openapi, ui
from caldec.service.core.body_limit import BodySizeLimit
from caldec.service.core.connections import quiet_accept_errors
from caldec.service.core.coordination import Coordination
from caldec.service.core.db import make_engine, make_session_factory
from caldec.service.core.errors import install_error_handlers
from caldec.service.core.extras import install_extra_handler
from caldec.service.core.json_body import JSONBodies
from caldec.service.core.logs import configure_logging
from caldec.service.core.metrics import RequestTimer
from caldec.service.core.metrics import router as metrics_router
from caldec.service.core.settings import Settings
from caldec.service.core.startup import DomainStart, Shared
from caldec.service.core.worker import Worker
from caldec.service.events import router as events_router
from caldec.service.inventory import startup as inventory
from caldec.service.migrate import schema_problem

_log = logging.getLogger("caldec")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. The database must already be migrated (``caldec migrate``)."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)
    quiet_accept_errors()
    app = FastAPI(
        title="caldec",
        version=__version__,
        description="Contextual bandits with calibrated confidence bounds (CalLinUCB).",
        lifespan=lambda app: _lifespan(app, settings),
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
        BodySizeLimit, max_bytes=settings.max_body_bytes, timeout=settings.body_timeout_seconds
    )
    app.add_middleware(Authenticate)  # outermost: no key, no body read
    shared = [health.router, api_docs.router, metrics_router, events_router, ui.router]
    for router in [*shared, *bandits.routers(settings), *inventory.routers(settings)]:
        app.include_router(router)
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI, settings: Settings) -> AsyncIterator[None]:
    """Open the database, start each domain (bandits, auth, inventory) and the worker that
    runs their jobs; stop them in reverse when the server stops."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(settings.blas_threads, user_api="blas")  # for the whole process
    engine = make_engine(
        settings.database_url,
        sqlite_synchronous=settings.sqlite_synchronous,
        timeout=settings.db_timeout_seconds,
    )
    problem = schema_problem(engine)
    if problem is not None:
        engine.dispose()
        raise RuntimeError(problem)
    shared = Shared(
        settings, engine, make_session_factory(engine), Coordination(engine, settings.coordination)
    )
    app.state.engine = engine
    app.state.session_factory = shared.factory
    app.state.coordination = shared.coordination
    parts: list[DomainStart] = [domain.start(app, shared) for domain in (bandits, auth, inventory)]
    worker = Worker(shared.coordination, interval=settings.scheduler_interval_seconds)
    for job in (job for part in parts for job in part.jobs):
        worker.register(job)
    if shared.coordination.elected:
        worker.tick()  # take the learner lock now if it is free
    app.state.worker = worker
    # Everything loaded so far (libraries, models) lives as long as the process: keep it out of
    # the garbage collector's full passes, which otherwise stall the event loop for ~150 ms
    # about once a second under load (the p99 of docs/load).
    gc.collect()
    gc.freeze()
    worker.start()
    _each(parts, "after_start")
    url = f"http://{settings.host}:{settings.port}"
    _log.info("caldec is serving: the dashboard at %s/ui, the API docs at %s/docs", url, url)
    try:
        yield
    finally:
        gc.unfreeze()
        _each(parts, "before_stop")
        worker.stop()
        _each(parts, "after_stop")
        worker.release()
        engine.dispose()


def _each(parts: list[DomainStart], stage: str) -> None:
    for part in parts:
        for step in getattr(part, stage):
            step()


def create_elected_app() -> FastAPI:
    """The app of one of ``caldec serve --workers N``'s processes: the settings from the
    environment, in elected mode (one learner among the workers)."""
    return create_app(Settings(coordination="elected"))
