"""Liveness and readiness endpoints."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.db import database_answers

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(request: Request) -> JSONResponse:
    """200 when the database answers, 503 otherwise."""
    if database_answers(request.app.state.engine):
        return JSONResponse({"status": "ok"})
    return JSONResponse({"type": "unavailable", "detail": "database does not answer"}, 503)


@router.get("/livez")
def livez() -> dict[str, str]:
    """200 while the process serves requests (no database work: the benchmark's ceiling)."""
    return {"status": "ok"}
