"""ASGI middleware that reads every request body as JSON, whatever its Content-Type says.

``curl -d '{...}'`` sends ``application/x-www-form-urlencoded``; the API takes only JSON, so it
treats such bodies as the JSON they are instead of failing on the header.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Receive, Scope, Send

_JSON = b"application/json"


class JSONBodies:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope.get("method") in ("POST", "PUT", "PATCH"):
            headers = [(k, v) for k, v in scope.get("headers", []) if k != b"content-type"]
            content_type = dict(scope.get("headers", [])).get(b"content-type", b"")
            if b"json" not in content_type:
                scope = {**scope, "headers": [*headers, (b"content-type", _JSON)]}
        await self.app(scope, receive, send)
