"""``caldec keys create|list|revoke``: API keys in the database at CALDEC_DATABASE_URL."""

from __future__ import annotations

import json

import typer
from sqlalchemy.orm import Session, sessionmaker

from caldec.cli.common import database, service_errors

keys_app = typer.Typer(help="API keys (stored hashed) with scopes.", no_args_is_help=True)


def _unknown_policies(factory: sessionmaker[Session], names: list[str]) -> list[str]:
    """The names in ``names`` that no policy has (a key for them could never be used)."""
    from sqlalchemy import select

    from caldec.service.bandits.tables import PolicyRow
    from caldec.service.core.db import session_scope

    if not names:
        return []
    with session_scope(factory) as session:
        known = set(session.scalars(select(PolicyRow.name).where(PolicyRow.name.in_(names))))
    return sorted(set(names) - known)


def _is_name(value: str) -> bool:
    """A name the API takes for a store (``service.core.schemas.Name``)."""
    import re

    from caldec.service.core.schemas import NAME_PATTERN

    return len(value) <= 100 and re.fullmatch(NAME_PATTERN, value) is not None


@keys_app.command("create")
def keys_create(
    name: str = typer.Option(..., help="who or what uses the key"),
    scope: list[str] = typer.Option(..., help="admin, decide, feedback or metrics (repeatable)"),
    policy: list[str] | None = typer.Option(None, help="restrict to these policies (repeatable)"),
    inventory: bool | None = typer.Option(
        None,
        "--inventory/--no-inventory",
        help="the inventory grant (/order, /orders, /webhooks/sales, /inventory/...); default: "
        "granted unless the key is restricted to policies",
    ),
    store: list[str] | None = typer.Option(
        None, help="restrict inventory access to these stores (repeatable; implies --inventory)"
    ),
) -> None:
    """Create a key and print it once; only its hash is stored."""
    from caldec.service.auth.keys import create_key

    bad = [s for s in store or [] if not _is_name(s)]
    if bad:
        typer.echo(f"caldec: error: not a store name (1-100 of A-Z a-z 0-9 _ . : -): {bad[0]!r}",
                   err=True)  # fmt: skip
        raise typer.Exit(2)
    with database() as factory:
        unknown = _unknown_policies(factory, policy or [])
        if unknown:
            typer.echo(f"caldec: error: unknown policy: {', '.join(unknown)}", err=True)
            raise typer.Exit(2)
        with service_errors():
            key, info = create_key(factory, name, scope, policy or None, inventory, store or None)
    typer.echo(json.dumps({"key": key, **info}, indent=2))


@keys_app.command("list")
def keys_list() -> None:
    """Every key's id, name, scopes, policies, inventory grant, stores and dates (never the
    key)."""
    from caldec.service.auth.keys import list_keys

    with database() as factory:
        typer.echo(json.dumps(list_keys(factory), indent=2))


@keys_app.command("revoke")
def keys_revoke(key_id: str = typer.Argument(..., help="the key id (cdk_<id>_...)")) -> None:
    """Revoke a key; servers stop accepting it within CALDEC_KEY_CACHE_SECONDS."""
    from caldec.service.auth.keys import revoke_key

    with database() as factory, service_errors():
        info = revoke_key(factory, key_id)
    typer.echo(json.dumps(info, indent=2))
