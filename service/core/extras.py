"""The optional parts of an install (pyproject's extras) and the 501 a request gets when the
extra its route needs is missing: ``pip install caldec`` is the bandit service alone, and the
inventory planner's modules are imported on its first request (README, "Install")."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from caldec.service.core.errors import error_body

log = logging.getLogger("caldec")

# the top-level module -> the extra that installs it
EXTRA_OF = {
    "torch": "inventory",
    "pandas": "inventory",
    "numba": "inventory",
    "llvmlite": "inventory",
    "matplotlib": "inventory",
    "lightgbm": "inventory",
    "pyarrow": "bench",
    "sklearn": "bench",
    "gymnasium": "mbrl",
    "mujoco": "mbrl",
    "ray": "mbrl",
}


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The extra whose absence raised ``exc``, or None for any other missing module."""
    return EXTRA_OF.get((exc.name or "").split(".")[0])


def needs_extra_message(exc: ModuleNotFoundError) -> str:
    extra = missing_extra(exc)
    return f"this needs the {extra!r} extra ({exc.name} is not installed): " + (
        f"pip install 'caldec[{extra}]'"
    )


def install_extra_handler(app: FastAPI) -> None:
    """A missing optional module is a 501 naming the extra; any other is a bug (a 500)."""

    @app.exception_handler(ModuleNotFoundError)
    async def _missing(_: Request, exc: ModuleNotFoundError) -> JSONResponse:
        if missing_extra(exc) is None:
            raise exc
        return JSONResponse(error_body("not_installed", needs_extra_message(exc)), 501)
