"""Prometheus metrics (``GET /metrics``) and the request-timing middleware.

Counters and histograms live in one module-level ``REGISTRY`` and count what this process did.
This module holds the shared ones (request latency per route template, database timeouts) and
the scrape-time collectors' registration; each domain defines its own counters and gauges
(``service/bandits/metrics.py``, ``service/inventory/metrics.py``) on the same registry.
"""

from __future__ import annotations

import os
import re
import time

from fastapi import APIRouter, Request, Response
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest, multiprocess
from prometheus_client.registry import Collector
from sqlalchemy.orm import Session, sessionmaker
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from caldec.service.core.principal import Principal, principal_of

REGISTRY = CollectorRegistry()
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)

REQUESTS = Histogram(
    "caldec_request_duration_seconds",
    "Request latency by route template, method and status code.",
    ["method", "route", "status"],
    buckets=LATENCY_BUCKETS,
    registry=REGISTRY,
)
DB_TIMEOUTS = Counter(
    "caldec_database_unavailable",
    "Requests answered 503 because the database did not answer in time.",
    registry=REGISTRY,
)


class DatabaseCollector(Collector):
    """Gauges read from the database at scrape time (so every process reports the same numbers,
    whichever one wrote them). Each ``/metrics`` request binds ``factory`` before collecting."""

    def __init__(self) -> None:
        self.factory: sessionmaker[Session] | None = None


DATABASE_COLLECTORS: list[DatabaseCollector] = []


def register_database_collector(collector: DatabaseCollector) -> None:
    """A domain's scrape-time gauges (``service/bandits/metrics.py``)."""
    REGISTRY.register(collector)
    DATABASE_COLLECTORS.append(collector)


router = APIRouter()


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    """Prometheus text exposition: this process's metrics, or with ``PROMETHEUS_MULTIPROC_DIR``
    set (``caldec serve --workers N``) the sum over every worker."""
    for collector in DATABASE_COLLECTORS:
        collector.factory = request.app.state.session_factory
    registry = REGISTRY
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        for collector in DATABASE_COLLECTORS:
            registry.register(collector)
    text = generate_latest(registry)
    principal = principal_of(request.scope)
    if principal is not None and _restricted(principal):
        text = visible_lines(text, principal.policies, inventory=_every_store(principal))
    return Response(text, media_type=CONTENT_TYPE)


_POLICY_LABEL = re.compile(rb'policy="((?:[^"\\]|\\.)*)"')


# series that count every tenant's traffic together: shown only to keys that see everything
_SHARED = (b"caldec_request_duration_seconds",)
_INVENTORY = (b"caldec_orders", b"caldec_sales")


def _every_store(principal: Principal) -> bool:
    return principal.inventory and principal.stores is None


def _restricted(principal: Principal) -> bool:
    return principal.policies is not None or not _every_store(principal)


def visible_lines(text: bytes, allowed: frozenset[str] | None, *, inventory: bool = True) -> bytes:
    """The exposition as a restricted key may see it: without the samples of policies it may
    not use (``allowed``; ``None``: every policy), without the inventory's series unless it
    may use every store, and without the request timings, which count every tenant's
    requests together."""
    hidden = _SHARED + (() if inventory else _INVENTORY)
    keep = []
    for line in text.splitlines(keepends=True):
        name = line[7:] if line.startswith((b"# HELP ", b"# TYPE ")) else line
        if name.startswith(hidden):
            continue
        found = _POLICY_LABEL.search(line)
        if found is None or allowed is None or found.group(1).decode() in allowed:
            keep.append(line)
    return b"".join(keep)


class RequestTimer:
    """Pure ASGI middleware: time every HTTP request by its route template (not its raw path).

    Install it innermost (``add_middleware`` first): middleware that copies the scope would
    otherwise hide the router's ``scope["route"]`` from it.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            REQUESTS.labels(scope["method"], _template(scope), str(status["code"])).observe(
                time.perf_counter() - started
            )


def _template(scope: Scope) -> str:
    """The matched route's path template (the router sets ``scope["route"]``)."""
    route = scope.get("route")
    return str(getattr(route, "path", None) or "unmatched")
