"""Errors of the service layer and the handlers that render them as ``{"type", "detail"}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException

from models.errors import ModelInputError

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


class PayloadTooLarge(ServiceError):
    status_code = 413
    type = "payload_too_large"


class Unauthorized(ServiceError):
    status_code = 401
    type = "unauthorized"


class Forbidden(ServiceError):
    status_code = 403
    type = "forbidden"


class RefitUnavailable(ServiceError):
    status_code = 409
    type = "refit_unavailable"


def error_body(type_: str, detail: str) -> dict[str, str]:
    return {"type": type_, "detail": detail}


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
        parts.append(f"{loc or 'body'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def install_error_handlers(app: FastAPI) -> None:
    """Render every error as ``{"type", "detail"}``; bad input is always a 4xx."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(error_body(exc.type, exc.message), status_code=exc.status_code)

    @app.exception_handler(ModelInputError)
    async def _model_input(_: Request, exc: ModelInputError) -> JSONResponse:
        return JSONResponse(error_body("invalid_input", str(exc)), status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(error_body("validation_error", _validation_detail(exc)), 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = "not_found" if exc.status_code == 404 else "http_error"
        return JSONResponse(error_body(kind, str(exc.detail)), status_code=exc.status_code)

    async def _database_unavailable(_: Request, exc: Exception) -> JSONResponse:
        # the database went away (or is locked, or the pool is exhausted): nothing was
        # committed, so the caller may retry; pool_pre_ping reconnects once it is back
        log.warning("database unavailable: %s", str(exc).splitlines()[0] if str(exc) else exc)
        return JSONResponse(
            error_body("database_unavailable", "the database is not answering; retry shortly"),
            status_code=503,
            headers={"Retry-After": str(RETRY_AFTER_SECONDS)},
        )

    for kind in (OperationalError, InterfaceError, PoolTimeout):
        app.add_exception_handler(kind, _database_unavailable)

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", exc_info=exc)
        return JSONResponse(error_body("internal_error", "internal server error"), 500)
