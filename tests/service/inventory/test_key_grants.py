"""The inventory grant on API keys: kept by keys made before it existed (migration 0009), and
given or refused by ``caldec keys create`` (issue 26)."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import MetaData, Table, create_engine, insert, text

from caldec.service.app import create_app
from caldec.service.migrate import upgrade
from tests.service.conftest import make_settings


# ------------------------------------------------------------------ migration 0009
def test_an_old_key_keeps_the_inventory_access_it_had(database_url: str) -> None:
    """Keys made before grants existed: one for every policy keeps inventory access, one
    limited to policies has none (it should never have had it)."""
    upgrade(database_url, "0008")
    engine = create_engine(database_url)
    keys = Table("api_keys", MetaData(), autoload_with=engine)  # as revision 0008 made it
    with engine.begin() as conn:
        for key_id, policies in (("old-all", None), ("old-alpha", ["alpha"])):
            conn.execute(
                insert(keys).values(
                    key_id=key_id, secret_sha256="0" * 64, name=key_id, scopes=["decide"],
                    policies=policies, created_at=dt.datetime.now(dt.UTC),
                )
            )  # fmt: skip
    upgrade(database_url)
    with engine.connect() as conn:
        rows = dict(conn.execute(text("SELECT key_id, inventory FROM api_keys")).all())
        stores = set(conn.execute(text("SELECT stores FROM api_keys")).scalars())
    engine.dispose()
    assert {k: bool(v) for k, v in rows.items()} == {"old-all": True, "old-alpha": False}
    assert stores == {None}


# ------------------------------------------------------------------ caldec keys
def test_keys_create_takes_the_inventory_grant_and_stores(
    migrated_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from caldec.cli.serve import app as cli

    monkeypatch.setenv("CALDEC_DATABASE_URL", migrated_url)
    with TestClient(create_app(make_settings(migrated_url))) as client:  # --policy needs one
        policy = {"name": "alpha", "algorithm": "linucb", "arms": ["a", "b"], "n_features": 2}
        assert client.post("/policies", json=policy).status_code == 201
    runner = CliRunner()

    def create(*args: str) -> Any:
        return runner.invoke(cli, ["keys", "create", "--name", "k", "--scope", "decide", *args])

    made = {
        flags: json.loads(create(*flags).stdout)
        for flags in [(), ("--no-inventory",), ("--store", "s1", "--store", "s2"),
                      ("--policy", "alpha"), ("--policy", "alpha", "--inventory")]
    }  # fmt: skip
    assert {flags: (k["inventory"], k["stores"]) for flags, k in made.items()} == {
        (): (True, None),
        ("--no-inventory",): (False, None),
        ("--store", "s1", "--store", "s2"): (True, ["s1", "s2"]),
        ("--policy", "alpha"): (False, None),  # a key limited to policies: no inventory
        ("--policy", "alpha", "--inventory"): (True, None),
    }
    listed = json.loads(runner.invoke(cli, ["keys", "list"]).stdout)
    assert [(k["inventory"], k["stores"]) for k in listed] == [
        (k["inventory"], k["stores"]) for k in made.values()
    ]
    for bad in (("--store", "s1", "--no-inventory"), ("--store", "not a store")):
        refused = create(*bad)
        assert refused.exit_code == 2 and "store" in refused.output, refused.output
    assert len(json.loads(runner.invoke(cli, ["keys", "list"]).stdout)) == len(made)
