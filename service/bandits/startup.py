"""The bandit domain's part of the app: its routers, and what it starts with the server (the
policies' registry, the decision log, the worker's job, the evaluation runner)."""

from __future__ import annotations

import threading

from fastapi import APIRouter, FastAPI

from caldec.models.bandits.exploration import warm_up as thompson_warm_up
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
from caldec.service.core.db import make_engine, make_session_factory, session_scope
from caldec.service.core.settings import Settings
from caldec.service.core.startup import DomainStart, Shared


def routers(settings: Settings) -> list[APIRouter]:
    found = [bandit_router, log_router, lifecycle_router, stats_router, pending_router]
    return [*found, bench_router] if settings.bench_endpoints else found


def start(app: FastAPI, shared: Shared) -> DomainStart:
    settings, factory, coordination = shared.settings, shared.factory, shared.coordination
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
    app.state.registry = registry
    committer = decision_log.start(shared.engine, settings, coordination)
    app.state.decision_log = committer
    threading.Thread(  # the exact Thompson probability, compiled now, not on the first decision
        target=thompson_warm_up, name="caldec-thompson-warm-up", daemon=True
    ).start()
    job = BanditJob(
        factory, registry, coordination,
        snapshot_every=settings.snapshot_every,
        sync_interval=settings.sync_interval_seconds,
        publish_keep=settings.publish_keep,
        max_blob_bytes=settings.max_blob_bytes,
    )  # fmt: skip
    evaluations = EvaluationRunner(factory, timeout_seconds=settings.evaluation_timeout_seconds)
    app.state.evaluations = evaluations
    return DomainStart(
        jobs=[job],
        after_start=[evaluations.start],
        before_stop=[evaluations.stop],
        after_stop=[] if committer is None else [committer.stop],
    )
