"""Prometheus metrics (``GET /metrics``) and the request-timing middleware.

Counters and histograms live in one module-level ``REGISTRY`` and count what this process did:
decisions, rewards (recorded or duplicate), orders, sales, refit runs (accepted, rejected,
unavailable, failed) with their durations, and request latency per route template. The
calibration error per policy and model version is read from the model-versions table at scrape
time, so it is the same whichever process (server worker, scheduler, ``caldec refit``) did the
refit.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from typing import Any

from fastapi import APIRouter, Request, Response
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest, multiprocess
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.principal import principal_of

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
DECISIONS = Counter(
    "caldec_decisions", "Decisions served and logged.", ["policy"], registry=REGISTRY
)
REWARDS = Counter(
    "caldec_rewards", "Reward events received.", ["policy", "status"], registry=REGISTRY
)
QUARANTINED = Counter(
    "caldec_quarantined_rewards",
    "Logged rewards the model could not learn (flagged and skipped, see GET /policies/{name}).",
    ["policy"],
    registry=REGISTRY,
)
DB_TIMEOUTS = Counter(
    "caldec_database_unavailable",
    "Requests answered 503 because the database did not answer in time.",
    registry=REGISTRY,
)
ORDERS = Counter("caldec_orders", "Orders served and logged.", ["planner"], registry=REGISTRY)
SALES = Counter("caldec_sales", "Sales outcomes received.", ["status"], registry=REGISTRY)
REFITS = Counter(
    "caldec_refit_runs", "Recalibrator refit runs by result.", ["policy", "result"],
    registry=REGISTRY,
)  # fmt: skip
REFIT_SECONDS = Histogram(
    "caldec_refit_duration_seconds",
    "Recalibrator refit duration.",
    ["policy"],
    buckets=(0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 30.0, 120.0),
    registry=REGISTRY,
)


class CalibrationCollector(Collector):
    """The held-out calibration error of each policy's stored model versions (eq. 2)."""

    def __init__(self) -> None:
        self.factory: sessionmaker[Session] | None = None

    def collect(self) -> Iterator[GaugeMetricFamily]:
        gauge = GaugeMetricFamily(
            "caldec_calibration_error",
            "Held-out calibration error of a policy's model version (eq. 2 of the PIT values; "
            "the Brier reliability for 0/1 rewards), by recalibrator (raw: before "
            "recalibration).",
            labels=["policy", "version", "kind"],
        )
        latest = GaugeMetricFamily(
            "caldec_model_version", "The newest stored model version of each policy.",
            labels=["policy"],
        )  # fmt: skip
        if self.factory is not None:
            for policy, version, metrics in _version_metrics(self.factory):
                for kind, value in _calibration_values(metrics).items():
                    gauge.add_metric([policy, str(version), kind], value)
            for policy, version in _latest_versions(self.factory):
                latest.add_metric([policy], float(version))
        yield gauge
        yield latest


def _version_metrics(factory: sessionmaker[Session]) -> list[tuple[str, int, dict[str, Any]]]:
    from service.bandits.tables import ModelVersionRow, PolicyRow

    with factory() as session:
        rows = session.execute(
            select(PolicyRow.name, ModelVersionRow.version, ModelVersionRow.metrics)
            .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
            .where(ModelVersionRow.reason == "refit")
            .order_by(PolicyRow.name, ModelVersionRow.version)
        ).all()
    return [(str(n), int(v), dict(m or {})) for n, v, m in rows]


def _latest_versions(factory: sessionmaker[Session]) -> list[tuple[str, int]]:
    from service.bandits.tables import ModelVersionRow, PolicyRow

    with factory() as session:
        rows = session.execute(
            select(PolicyRow.name, func.max(ModelVersionRow.version))
            .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
            .group_by(PolicyRow.name)
        ).all()
    return [(str(n), int(v)) for n, v in rows]


def _calibration_values(metrics: dict[str, Any]) -> dict[str, float]:
    """The ``calibration_error_*`` numbers a refit stored: raw, serving (before), candidate."""
    kinds = ("raw", "serving", "candidate", "after")
    out: dict[str, float] = {}
    for kind in kinds:
        value = metrics.get(f"calibration_error_{kind}")
        if isinstance(value, int | float):
            out[kind] = float(value)
    return out


CALIBRATION = CalibrationCollector()
REGISTRY.register(CALIBRATION)

router = APIRouter()


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    """Prometheus text exposition: this process's metrics, or with ``PROMETHEUS_MULTIPROC_DIR``
    set (``caldec serve --workers N``) the sum over every worker."""
    CALIBRATION.factory = request.app.state.session_factory
    registry = REGISTRY
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
        registry.register(CALIBRATION)
    text = generate_latest(registry)
    allowed = _allowed_policies(request)
    if allowed is not None:
        text = visible_lines(text, allowed)
    return Response(text, media_type=CONTENT_TYPE)


_POLICY_LABEL = re.compile(rb'policy="((?:[^"\\]|\\.)*)"')


def _allowed_policies(request: Request) -> frozenset[str] | None:
    principal = principal_of(request.scope)
    return None if principal is None else principal.policies


def visible_lines(text: bytes, allowed: frozenset[str]) -> bytes:
    """The exposition without the samples of policies a restricted key may not see."""
    keep = []
    for line in text.splitlines(keepends=True):
        found = _POLICY_LABEL.search(line)
        if found is None or found.group(1).decode() in allowed:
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
