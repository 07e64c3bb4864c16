"""Liveness and readiness endpoints."""

from __future__ import annotations

import os

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from caldec.service.core.db import database_answers
from caldec.service.core.worker import Worker

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(request: Request) -> JSONResponse:
    """200 when the database answers, 503 otherwise. Says which process answered and its
    role: single, or learner / follower under ``caldec serve --workers N``."""
    if database_answers(request.app.state.engine):
        worker = getattr(request.app.state, "worker", None)
        return JSONResponse({"status": "ok", "pid": os.getpid(), "role": _role(worker)})
    return JSONResponse({"type": "unavailable", "detail": "database does not answer"}, 503)


def _role(worker: Worker | None) -> str:
    if worker is None or not worker.coordination.elected:
        return "single"
    return worker.role


@router.get("/livez")
async def livez() -> dict[str, str]:
    """200 while the process serves requests: answered on the event loop with no database
    work, so a stalled database or a full thread pool does not hold it up."""
    return {"status": "ok"}
