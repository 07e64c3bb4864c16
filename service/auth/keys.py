"""Creating, listing, revoking and checking API keys.

A key reads ``cdk_<key id>_<secret>``: the key id (8 hex digits) finds the row, the secret
(32 random bytes, URL-safe base64) is compared by its SHA-256 in constant time. A plain hash is
enough because the secret is random and long, not a password. Scopes: ``admin`` (create and
change policies, refit), ``decide`` (``/choose-arm``, ``/order``), ``feedback`` (the
webhooks), ``metrics`` (``/metrics`` and the API docs, which ``admin`` may read too); ``read``
(GET endpoints) is implied by every scope.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.auth.tables import ApiKeyRow
from caldec.service.core.db import session_scope, utcnow
from caldec.service.core.errors import InvalidInput, NotFound
from caldec.service.core.principal import Principal

SCOPES = ("admin", "decide", "feedback", "metrics")
PREFIX = "cdk"


def _sha256(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_key(
    factory: sessionmaker[Session],
    name: str,
    scopes: list[str],
    policies: list[str] | None,
    inventory: bool | None = None,
    stores: list[str] | None = None,
) -> tuple[str, dict[str, Any]]:
    """Store a new key; returns the key itself (shown once) and its description.

    Inventory access is its own grant: by default a key has it when it is not limited to
    policies; ``stores`` limits it to those stores (and implies it)."""
    if inventory is None:
        inventory = not policies or bool(stores)
    if stores and not inventory:
        raise InvalidInput("stores limit inventory access; they need the inventory grant")
    # a key for some stores and no named policy is an inventory key: it may use no policy
    # (an empty list, unlike None, which is every policy)
    allowed = sorted(set(policies)) if policies else ([] if stores else None)
    unknown = sorted(set(scopes) - set(SCOPES))
    if not scopes or unknown:
        raise InvalidInput(f"scopes must be some of {', '.join(SCOPES)}; got {scopes}")
    key_id = secrets.token_hex(4)
    secret = secrets.token_urlsafe(32)
    row = ApiKeyRow(
        key_id=key_id,
        secret_sha256=_sha256(secret),
        name=name,
        scopes=sorted(set(scopes)),
        policies=allowed,
        inventory=inventory,
        stores=sorted(set(stores)) if stores else None,
    )
    with session_scope(factory) as session:
        session.add(row)
        session.commit()
        return f"{PREFIX}_{key_id}_{secret}", describe(row)


def describe(row: ApiKeyRow) -> dict[str, Any]:
    return {
        "key_id": row.key_id,
        "name": row.name,
        "scopes": row.scopes,
        "policies": row.policies,
        "inventory": bool(row.inventory),
        "stores": row.stores,
        "created_at": row.created_at.isoformat() if row.created_at else None,
        "revoked_at": row.revoked_at.isoformat() if row.revoked_at else None,
    }


def list_keys(factory: sessionmaker[Session]) -> list[dict[str, Any]]:
    with session_scope(factory) as session:
        rows = session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)).all()
        return [describe(r) for r in rows]


def revoke_key(factory: sessionmaker[Session], key_id: str) -> dict[str, Any]:
    with session_scope(factory) as session:
        row = session.scalar(select(ApiKeyRow).where(ApiKeyRow.key_id == key_id))
        if row is None:
            raise NotFound(f"no key {key_id!r}")
        if row.revoked_at is None:
            row.revoked_at = utcnow()
            session.commit()
        return describe(row)


class KeyChecker:
    """Checks presented keys against the table, caching answers for ``ttl`` seconds.

    A revoked key therefore stops working within ``ttl`` seconds in every process.
    """

    def __init__(self, factory: sessionmaker[Session], ttl: float = 5.0) -> None:
        self.factory = factory
        self.ttl = ttl
        self._cache: dict[str, tuple[float, Principal | None]] = {}
        self._lock = threading.Lock()

    def cached(self, presented: str) -> tuple[bool, Principal | None]:
        """(True, answer) when a fresh answer for ``presented`` is cached."""
        with self._lock:
            hit = self._cache.get(presented)
        if hit is not None and time.monotonic() - hit[0] < self.ttl:
            return True, hit[1]
        return False, None

    def check(self, presented: str) -> Principal | None:
        now = time.monotonic()
        with self._lock:
            hit = self._cache.get(presented)
        if hit is not None and now - hit[0] < self.ttl:
            return hit[1]
        principal = self._lookup(presented)
        with self._lock:
            if len(self._cache) > 10_000:
                self._cache.clear()
            self._cache[presented] = (now, principal)
        return principal

    def _lookup(self, presented: str) -> Principal | None:
        parts = presented.split("_", 2)
        if len(parts) != 3 or parts[0] != PREFIX:
            return None
        _, key_id, secret = parts
        with session_scope(self.factory) as session:
            row = session.scalar(select(ApiKeyRow).where(ApiKeyRow.key_id == key_id))
            if row is None or row.revoked_at is not None:
                return None
            if not hmac.compare_digest(row.secret_sha256, _sha256(secret)):
                return None
            policies = None if row.policies is None else frozenset(row.policies)
            stores = frozenset(row.stores) if row.stores else None
            return Principal(
                row.key_id, row.name, frozenset(row.scopes), policies, bool(row.inventory), stores
            )
