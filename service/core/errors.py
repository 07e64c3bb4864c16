"""Errors of the service layer and the handlers that render them as ``{"type", "detail"}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from caldec.models.errors import ModelInputError
from caldec.service.core.metrics import DB_TIMEOUTS

log = logging.getLogger("caldec")
RETRY_AFTER_SECONDS = 1


class ServiceError(Exception):
    """Root of the service's errors: a message, an HTTP status and a machine-readable type."""

    status_code = 500
    type = "service_error"

    def __init__(self, message: str, status_code: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        if status_code is not None:
            self.status_code = status_code


class NotFound(ServiceError):
    status_code = 404
    type = "not_found"


class Conflict(ServiceError):
    status_code = 409
    type = "conflict"


class InvalidInput(ServiceError):
    status_code = 422
    type = "invalid_input"


class QuotaExceeded(ServiceError):
    status_code = 409
    type = "quota_exceeded"


class PayloadTooLarge(ServiceError):
    """A request body over ``CALDEC_MAX_BODY_BYTES`` (``service.core.body_limit`` answers it)."""

    status_code = 413
    type = "payload_too_large"


class RequestTimeout(ServiceError):
    """A body not received within ``CALDEC_BODY_TIMEOUT_SECONDS`` (``service.core.body_limit``)."""

    status_code = 408
    type = "request_timeout"


class Unauthorized(ServiceError):
    status_code = 401
    type = "unauthorized"


class Forbidden(ServiceError):
    status_code = 403
    type = "forbidden"


class PolicyUnavailable(ServiceError):
    """A policy whose stored state could not be loaded (the others serve)."""

    status_code = 503
    type = "policy_unavailable"


class DatabaseUnavailable(ServiceError):
    """The database did not answer within ``CALDEC_DB_TIMEOUT_SECONDS``."""

    status_code = 503
    type = "database_unavailable"


class RefitUnavailable(ServiceError):
    status_code = 409
    type = "refit_unavailable"


def error_body(type_: str, detail: str) -> dict[str, str]:
    return {"type": type_, "detail": detail}


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        if err.get("type") == "json_invalid":  # pydantic's loc is ("body", character)
            why = (err.get("ctx") or {}).get("error")
            at = f"at character {err.get('loc', ('body', '?'))[-1]}"
            parts.append(f"the body is not valid JSON ({at}{f': {why}' if why else ''})")
            continue
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
        parts.append(f"{loc or 'body'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _allowed(request: Request) -> str:
    """Every method some route serves at the request's path (Starlette's 405 names only the
    first such route's), probed on a fresh scope (routing has written into the request's)."""

    def served(method: str) -> bool:
        scope = {"type": "http", "path": request.scope["path"], "method": method, "root_path": ""}
        return any(route.matches(scope)[0] is Match.FULL for route in request.app.router.routes)

    return ", ".join(m for m in METHODS if served(m))


def _http_detail(request: Request, exc: StarletteHTTPException, allowed: str | None) -> str:
    """The router's bare "Not Found" and "Method Not Allowed", said with the request's method
    and path (at most 200 characters of it, escaped)."""
    detail, path = str(exc.detail), repr(request.url.path[:200])
    if exc.status_code == 404 and detail == "Not Found":
        return f"no route {request.method} {path}: the routes are listed at /docs"
    if exc.status_code == 405 and detail == "Method Not Allowed":
        return f"{request.method} is not allowed on {path}" + (
            f"; allowed: {allowed}" if allowed else ""
        )
    return detail


def install_error_handlers(app: FastAPI) -> None:
    """Render every error as ``{"type", "detail"}``; bad input is always a 4xx."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        headers = {"Retry-After": str(RETRY_AFTER_SECONDS)} if exc.status_code == 503 else None
        return JSONResponse(
            error_body(exc.type, exc.message), status_code=exc.status_code, headers=headers
        )

    @app.exception_handler(ModelInputError)
    async def _model_input(_: Request, exc: ModelInputError) -> JSONResponse:
        return JSONResponse(error_body("invalid_input", str(exc)), status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(error_body("validation_error", _validation_detail(exc)), 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = "not_found" if exc.status_code == 404 else "http_error"
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed(request) or headers.get("Allow", "")
        return JSONResponse(
            error_body(kind, _http_detail(request, exc, headers.get("Allow"))),
            status_code=exc.status_code,
            headers=headers or None,
        )

    async def _database_unavailable(_: Request, exc: Exception) -> JSONResponse:
        # the database went away (or is locked, or the pool is exhausted): nothing was
        # committed, so the caller may retry; pool_pre_ping reconnects once it is back
        DB_TIMEOUTS.inc()
        log.warning("database unavailable: %s", str(exc).splitlines()[0] if str(exc) else exc)
        return JSONResponse(
            error_body("database_unavailable", "the database is not answering; retry shortly"),
            status_code=503,
            headers={"Retry-After": str(RETRY_AFTER_SECONDS)},
        )

    for kind in (OperationalError, InterfaceError, PoolTimeout):
        app.add_exception_handler(kind, _database_unavailable)

    @app.exception_handler(DataError)
    async def _data_error(_: Request, exc: DataError) -> JSONResponse:
        # a value the database cannot store (the schemas should have refused it first)
        log.warning("the database refused a value: %s", type(exc.orig).__name__)
        return JSONResponse(
            error_body("invalid_input", "the database refused a value of this request"), 422
        )

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", exc_info=exc)
        return JSONResponse(error_body("internal_error", "internal server error"), 500)
