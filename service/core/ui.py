"""``/ui``: the dashboard, three static files served from the package (no CDN, no build step).

The page and its assets hold no data, so they answer without a key (like a login page); every
number on it comes from the API, with the key the user types in (kept in the tab's
``sessionStorage``), so in keys mode the dashboard shows nothing without one.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from caldec.service.core.errors import NotFound

ASSETS = Path(__file__).parents[1] / "dashboard"  # service/dashboard
TYPES = {"app.js": "text/javascript", "app.css": "text/css", "favicon.svg": "image/svg+xml"}
UI_PATHS = frozenset({"/", "/ui", "/favicon.ico", *(f"/ui/assets/{name}" for name in TYPES)})
GET_HEAD = ["GET", "HEAD"]  # HEAD answers as GET, without the body (uvicorn drops it)
NO_STORE = {"Cache-Control": "no-cache"}

router = APIRouter(include_in_schema=False)


@router.api_route("/", methods=GET_HEAD)
def root() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=307)


@router.api_route("/favicon.ico", methods=GET_HEAD)
def favicon() -> FileResponse:
    """The dashboard's icon, for browsers that ask at the root (it is an SVG)."""
    return FileResponse(ASSETS / "favicon.svg", media_type=TYPES["favicon.svg"])


@router.api_route("/ui", methods=GET_HEAD)
def page() -> FileResponse:
    return FileResponse(ASSETS / "index.html", media_type="text/html", headers=NO_STORE)


@router.api_route("/ui/assets/{name}", methods=GET_HEAD)
def asset(name: str) -> FileResponse:
    if name not in TYPES:
        raise NotFound(f"no dashboard asset {name!r}")
    return FileResponse(ASSETS / name, media_type=TYPES[name], headers=NO_STORE)
