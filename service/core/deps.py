"""FastAPI dependencies every domain's router shares: the session factory, the settings, the
coordination of workers, who is calling (API key) with which scope, and signed webhooks.

The key lookup itself is ``service.auth``'s (``app.state.key_checker``); this module only asks
it, so the domains depend on this module and never on ``service.auth``.
"""

from __future__ import annotations

from typing import Annotated, Protocol

from fastapi import Depends, Path, Query, Request, Response
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from caldec.service.core.coordination import Coordination
from caldec.service.core.errors import Forbidden, Unauthorized
from caldec.service.core.principal import Principal, principal_of
from caldec.service.core.settings import Settings
from caldec.service.core.signatures import HEADER, verify


class KeyLookup(Protocol):
    """What ``app.state.key_checker`` answers (``service.auth.keys.KeyChecker``)."""

    def cached(self, presented: str) -> tuple[bool, Principal | None]: ...

    def check(self, presented: str) -> Principal | None: ...


# async: FastAPI would run plain functions in its thread pool, one hop per dependency
async def _factory(request: Request) -> sessionmaker[Session]:
    factory: sessionmaker[Session] = request.app.state.session_factory
    return factory


async def _settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def _coordination(request: Request) -> Coordination:
    coordination: Coordination = request.app.state.coordination
    return coordination


SessionFactoryDep = Annotated[sessionmaker[Session], Depends(_factory)]
SettingsDep = Annotated[Settings, Depends(_settings)]
CoordinationDep = Annotated[Coordination, Depends(_coordination)]

# paging: the cursor a page starts after, and the most rows it may hold; a stored row's id
Cursor = Annotated[int, Query(ge=0, le=2**62)]
PageLimit = Annotated[int | None, Query(ge=1, le=10_000)]
RowId = Annotated[int, Path(ge=1, le=2**62)]


class Page:
    """A listing's page as asked (``after`` a cursor, at most ``limit`` rows, never more than
    ``CALDEC_PAGE_LIMIT``); ``follow`` tells the client where the next one starts."""

    def __init__(
        self,
        request: Request,
        response: Response,
        settings: SettingsDep,
        after: Cursor = 0,
        limit: PageLimit = None,
    ) -> None:
        self._request, self._response = request, response
        self.after = after
        self.size = min(limit or settings.page_limit, settings.page_limit)

    def follow(self, cursor: int | None) -> None:
        """The next page's ``after`` in ``X-Next-Cursor`` and a ``Link`` header (none when
        this page was the last)."""
        if cursor is not None:
            self._response.headers["X-Next-Cursor"] = str(cursor)
            url = self._request.url.include_query_params(after=cursor, limit=self.size)
            self._response.headers["Link"] = f'<{url}>; rel="next"'


PageDep = Annotated[Page, Depends()]


def _presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip() or None
    return request.headers.get("x-api-key") or None


async def current_principal(request: Request) -> Principal | None:
    """The caller's key, or ``None`` in open mode; 401 without a valid key in keys mode.

    A cached key is answered on the event loop; a lookup runs in the thread pool.
    """
    settings: Settings = request.app.state.settings
    if settings.auth == "open":
        return None
    known = principal_of(request.scope)  # found by the Authenticate middleware
    if known is not None:
        return known
    presented = _presented_key(request)
    if presented is None:
        raise Unauthorized("an API key is required: 'Authorization: Bearer <key>'")
    checker: KeyLookup = request.app.state.key_checker
    hit, principal = checker.cached(presented)
    if not hit:
        principal = await run_in_threadpool(checker.check, presented)
    if principal is None:
        raise Unauthorized("invalid or revoked API key")
    return principal


def require(scope: str | None):  # type: ignore[no-untyped-def]
    """A dependency that admits keys holding ``scope`` (any valid key when ``None``)."""

    async def dependency(request: Request) -> Principal | None:
        principal = await current_principal(request)
        if principal is not None and scope is not None and scope not in principal.scopes:
            raise Forbidden(f"this key lacks the {scope!r} scope")
        return principal

    return dependency


def check_policy(principal: Principal | None, policy: str) -> None:
    """403 when the key is restricted to other policies."""
    if principal is not None and not principal.may_use(policy):
        raise Forbidden(f"this key may not use policy {policy!r}")


NO_INVENTORY = "this key has no inventory access (create one with `caldec keys create --inventory`)"


def require_inventory(scope: str | None):  # type: ignore[no-untyped-def]
    """``require(scope)`` for an inventory route: the key must also hold the inventory grant."""
    scoped = require(scope)

    async def dependency(request: Request) -> Principal | None:
        principal: Principal | None = await scoped(request)
        if principal is not None and not principal.inventory:
            raise Forbidden(NO_INVENTORY)
        return principal

    return dependency


def check_store(principal: Principal | None, store: str | None) -> None:
    """403 when the key may not use ``store`` (``None``: a request without a store, which only
    a key for every store may make). The answer is the same whether the store exists or not."""
    if principal is None or principal.may_use_store(store):
        return
    if not principal.inventory:
        raise Forbidden(NO_INVENTORY)
    if store is None:
        raise Forbidden("this key may use only some stores: name one of them ('store')")
    raise Forbidden(f"this key may not use store {store!r}")


def check_every_store(principal: Principal | None, what: str) -> None:
    """403 unless the key has inventory access to every store (``what`` needs all of them)."""
    if principal is None:
        return
    if not principal.inventory:
        raise Forbidden(NO_INVENTORY)
    if principal.stores is not None:
        raise Forbidden(f"{what} needs a key with inventory access to every store")


async def signed_webhook(request: Request) -> None:
    """With ``CALDEC_WEBHOOK_SECRET`` set, the raw body must carry a valid, fresh signature."""
    settings: Settings = request.app.state.settings
    if settings.webhook_secret is None:
        return
    body = await request.body()
    reason = verify(
        settings.webhook_secret.get_secret_value(),
        body,
        request.headers.get(HEADER),
        settings.webhook_tolerance_seconds,
    )
    if reason is not None:
        raise Unauthorized(reason)


decide_key = require("decide")  # awaited inline by /choose-arm

ReadKey = Annotated[Principal | None, Depends(require(None))]
AdminKey = Annotated[Principal | None, Depends(require("admin"))]
DecideKey = Annotated[Principal | None, Depends(decide_key)]
FeedbackKey = Annotated[Principal | None, Depends(require("feedback"))]
Signed = Annotated[None, Depends(signed_webhook)]
# inventory routes: the scope, and the inventory grant (``check_store`` then checks the store)
InventoryReadKey = Annotated[Principal | None, Depends(require_inventory(None))]
InventoryAdminKey = Annotated[Principal | None, Depends(require_inventory("admin"))]
InventoryDecideKey = Annotated[Principal | None, Depends(require_inventory("decide"))]
InventoryFeedbackKey = Annotated[Principal | None, Depends(require_inventory("feedback"))]
