"""``/docs`` (Swagger UI) and ``/redoc`` served with no CDN: their JavaScript, CSS and icon
come from the ``fastapi-offline`` package's bundled copies (``/docs/assets/...``), and ReDoc
loads no web fonts, so both work on a machine without internet. ReDoc's bundle draws the
"API docs by Redocly" logo from ``cdn.redoc.ly``: that one image is served from here instead
(the bundle is rewritten once, in memory, to name ``/docs/assets/redocly-logo.svg``)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import fastapi_offline
from fastapi import APIRouter, HTTPException
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import FileResponse, HTMLResponse, Response

ASSETS = Path(fastapi_offline.__file__).parent / "static"
MEDIA = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
    "redocly-logo.svg": "image/svg+xml",
}
ASSET_PATHS = frozenset(f"/docs/assets/{name}" for name in MEDIA)
REDOCLY_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
# a plain stand-in for the attribution's logo (a small grey square): no request leaves
LOGO = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="16" height="16" viewBox="0 0 16 16">'
    '<rect width="16" height="16" rx="3" fill="#8a94a6"/></svg>'
)

router = APIRouter(include_in_schema=False)


@router.get("/docs")
def swagger_ui() -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url="openapi.json",
        title="caldec - Swagger UI",
        oauth2_redirect_url="/docs/oauth2-redirect",
        swagger_js_url="docs/assets/swagger-ui-bundle.js",
        swagger_css_url="docs/assets/swagger-ui.css",
        swagger_favicon_url="docs/assets/favicon.png",
    )


@router.get("/docs/oauth2-redirect")
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
def redoc() -> HTMLResponse:
    return get_redoc_html(
        openapi_url="openapi.json",
        title="caldec - ReDoc",
        redoc_js_url="docs/assets/redoc.standalone.js",
        redoc_favicon_url="docs/assets/favicon.png",
        with_google_fonts=False,
    )


@cache
def _redoc_bundle() -> bytes:
    """ReDoc's bundle with its one external URL (the attribution's logo) pointed here."""
    return (
        (ASSETS / "redoc.standalone.js")
        .read_bytes()
        .replace(REDOCLY_LOGO.encode(), b"/docs/assets/redocly-logo.svg")
    )


@router.get("/docs/assets/{name}")
def asset(name: str) -> Response:
    if name not in MEDIA:
        raise HTTPException(status_code=404, detail="no such asset")
    if name == "redoc.standalone.js":
        return Response(_redoc_bundle(), media_type=MEDIA[name])
    if name == "redocly-logo.svg":
        return Response(LOGO, media_type=MEDIA[name])
    return FileResponse(ASSETS / name, media_type=MEDIA[name])
