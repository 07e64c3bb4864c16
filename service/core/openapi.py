"""The OpenAPI schema as the API really behaves: every error answer is ``{"type", "detail"}``
(``ErrorBody``, not FastAPI's array-shaped ``HTTPValidationError``), each operation lists the
error statuses it can answer, and the key schemes are declared (bearer or ``X-API-Key``; none
in open mode). The fuzz test (``tests/service/test_fuzz_schema.py``) checks every answer it
gets against this schema."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

ERROR_REF = {"$ref": "#/components/schemas/ErrorBody"}
ERROR_BODY = {
    "title": "ErrorBody",
    "type": "object",
    "required": ["type", "detail"],
    "properties": {
        "type": {"type": "string", "description": "a stable machine-readable kind"},
        "detail": {"type": "string", "description": "what was wrong, for a person"},
    },
}
DESCRIPTIONS = {
    "400": "The request could not be read",
    "401": "No key, a bad key, or a bad webhook signature (keys mode)",
    "403": "The key lacks the scope or the policy",
    "404": "An unknown policy, event, arm or job",
    "408": "The body did not arrive in time",
    "409": "A conflict: a name or event id taken by another request, or a state that forbids it",
    "413": "The body is over the size limit",
    "422": "Invalid input; nothing was written",
    "501": "This install lacks the extra the route needs (pip install 'caldec[inventory]')",
    "503": "The database or the policy cannot answer now (see Retry-After)",
}
# the routes whose modules come with an extra (service/core/extras.py)
EXTRA_PATHS = ("/order", "/orders", "/orders/evaluate", "/webhooks/sales", "/inventory/")
OPEN_PATHS = frozenset({"/healthz", "/livez"})
KEYED: list[dict[str, list[str]]] = [{"bearer": []}, {"apiKey": []}, {}]


def _statuses(path: str, method: str, operation: dict[str, Any]) -> list[str]:
    if path in OPEN_PATHS:
        return ["503"]
    codes = ["401", "403", "422", "503"]
    if path != "/policies" or method != "post":
        codes.append("404")
    if method in ("post", "delete", "put", "patch"):
        codes += ["400", "408", "409", "413"]
    if path.startswith(EXTRA_PATHS):
        codes.append("501")
    return sorted(codes)


def truthful_schema(app: FastAPI) -> dict[str, Any]:
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas["ErrorBody"] = ERROR_BODY
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    components["securitySchemes"] = {
        "bearer": {"type": "http", "scheme": "bearer", "description": "cdk_<id>_<secret>"},
        "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
    }
    for path, item in schema.get("paths", {}).items():
        for method, operation in item.items():
            responses = operation.setdefault("responses", {})
            for code in _statuses(path, method, operation):
                responses[code] = {
                    "description": DESCRIPTIONS[code],
                    "content": {"application/json": {"schema": ERROR_REF}},
                }
            # in keys mode a key is needed; in open mode (the default) none is
            operation["security"] = (
                [] if path in OPEN_PATHS else [{"bearer": []}, {"apiKey": []}, {}]
            )
    return schema


def install(app: FastAPI) -> None:
    """``app.openapi()`` answers the truthful schema (built once)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = truthful_schema(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
