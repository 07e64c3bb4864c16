"""Who is calling: the API key a request was authenticated with, as every layer sees it.

``service.auth`` finds and checks keys; the endpoints' scope checks (``service.core.deps``) and the
metrics filter read the result from the request scope, so none of them imports ``service.auth``.
"""

from __future__ import annotations

from dataclasses import dataclass

from starlette.types import Scope

STATE_KEY = "caldec_principal"


@dataclass(frozen=True)
class Principal:
    key_id: str
    name: str
    scopes: frozenset[str]
    policies: frozenset[str] | None  # None: every policy
    # inventory is its own grant: a key limited to policies has none unless given it
    inventory: bool = True
    stores: frozenset[str] | None = None  # None: every store (with ``inventory``)

    def may_use(self, policy: str) -> bool:
        return self.policies is None or policy in self.policies

    def may_use_store(self, store: str | None) -> bool:
        """Inventory access for ``store`` (``None``: an order without a store, which only a
        key for every store may touch)."""
        if not self.inventory:
            return False
        return self.stores is None or (store is not None and store in self.stores)


def remember(scope: Scope, principal: Principal) -> None:
    """Leave the key found for this request in its scope (``Authenticate`` does)."""
    scope.setdefault("state", {})[STATE_KEY] = principal


def principal_of(scope: Scope) -> Principal | None:
    """The key ``Authenticate`` found for this request (``None`` in open mode)."""
    principal: Principal | None = scope.get("state", {}).get(STATE_KEY)
    return principal
