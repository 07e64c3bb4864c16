"""Authentication before anything else: in keys mode a request without a valid key is a 401
before its body is read or validated, so a caller without a key learns nothing from the API
(not even which bodies it would accept).

Only ``/livez`` and ``/healthz`` (probes of load balancers) and the dashboard's static page
(``/ui``, which holds no data: service/core/ui.py) answer without a key. ``/metrics``
and the API docs (``/docs``, ``/redoc``, ``/openapi.json``) need a key with the ``metrics`` or
the ``admin`` scope. The key found is left in the request's state for the endpoints'
scope checks (``service.core.deps``), which then do not look it up again.
"""

from __future__ import annotations

import orjson
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Receive, Scope, Send

from caldec.service.auth.keys import KeyChecker
from caldec.service.core.api_docs import ASSET_PATHS
from caldec.service.core.principal import remember
from caldec.service.core.ui import UI_PATHS

PUBLIC = frozenset({"/livez", "/healthz", *UI_PATHS})  # the dashboard's data needs a key
OPERATOR = frozenset(
    {"/metrics", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json", *ASSET_PATHS}
)
OPERATOR_SCOPES = frozenset({"metrics", "admin"})


def presented_key(headers: list[tuple[bytes, bytes]]) -> str | None:
    """The key of ``Authorization: Bearer <key>`` or ``X-API-Key``."""
    api_key = None
    for name, value in headers:
        if name == b"authorization":
            text = value.decode("latin-1")
            if text[:7].lower() == "bearer ":
                return text[7:].strip() or None
        elif name == b"x-api-key":
            api_key = value.decode("latin-1").strip() or None
    return api_key


async def _answer(send: Send, status: int, type_: str, detail: str) -> None:
    body = orjson.dumps({"type": type_, "detail": detail})
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    if status == 401:
        headers.append((b"www-authenticate", b'Bearer realm="caldec"'))
    if status == 503:
        headers.append((b"retry-after", b"1"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class Authenticate:
    """Pure ASGI middleware; a no-op in open mode."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = _route_path(scope)
        if scope["type"] != "http" or path in PUBLIC:
            await self.app(scope, receive, send)
            return
        state = scope["app"].state
        if state.settings.auth == "open":
            await self.app(scope, receive, send)
            return
        presented = presented_key(scope.get("headers", []))
        if presented is None or len(presented) > 200:
            await _answer(send, 401, "unauthorized", "an API key is required: 'Authorization: "
                          "Bearer <key>'")  # fmt: skip
            return
        checker: KeyChecker = state.key_checker
        hit, principal = checker.cached(presented)
        if not hit:
            try:
                principal = await run_in_threadpool(checker.check, presented)
            except (OperationalError, InterfaceError, PoolTimeout):  # outside the handlers
                await _answer(send, 503, "database_unavailable",
                              "the database is not answering; retry shortly")  # fmt: skip
                return
        if principal is None:
            await _answer(send, 401, "unauthorized", "invalid or revoked API key")
            return
        if path in OPERATOR and not principal.scopes & OPERATOR_SCOPES:
            await _answer(send, 403, "forbidden", "this needs a key with the 'metrics' scope")
            return
        remember(scope, principal)
        await self.app(scope, receive, send)


def _route_path(scope: Scope) -> str:
    """The path the router matches (without a ``--root-path`` prefix)."""
    path: str = scope.get("path", "")
    root: str = scope.get("root_path", "")
    return path[len(root) :] if root and path.startswith(root) else path
