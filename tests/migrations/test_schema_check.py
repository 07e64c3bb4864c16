"""A server refuses a database it cannot serve as it is (service/migrate.py, schema_problem):
one with no caldec schema, or one behind this caldec's newest revision, with one line naming
`caldec migrate`; a database at a newer revision than it knows is served."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from caldec.service.app import create_app
from caldec.service.migrate import alembic_config, schema_problem
from tests.service.conftest import make_settings


def _problem(url: str) -> str | None:
    engine = create_engine(url)
    try:
        return schema_problem(engine)
    finally:
        engine.dispose()


def test_a_database_is_served_at_the_newest_revision_or_a_newer_one(database_url: str) -> None:
    assert "has no caldec tables: run `caldec migrate` first" in str(_problem(database_url))
    config = alembic_config(database_url)
    command.upgrade(config, "0009")
    behind = str(_problem(database_url))
    assert "is at revision 0009" in behind and "run `caldec migrate`" in behind
    command.upgrade(config, "head")
    assert _problem(database_url) is None
    engine = create_engine(database_url)
    with engine.begin() as conn:  # a later caldec's migration, unknown here
        conn.execute(text("UPDATE alembic_version SET version_num = 'f00d'"))
    engine.dispose()
    assert _problem(database_url) is None


def test_the_server_does_not_start_on_a_database_behind_its_schema(database_url: str) -> None:
    command.upgrade(alembic_config(database_url), "0009")
    with (
        pytest.raises(RuntimeError, match="is at revision 0009"),
        TestClient(create_app(make_settings(database_url))),
    ):
        pass


def test_caldec_serve_before_caldec_migrate_is_one_line_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CALDEC_DATABASE_URL", f"sqlite:///{tmp_path}/fresh.db")
    result = CliRunner().invoke(cli, ["serve", "--port", "1"])
    assert result.exit_code == 1, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("caldec: error: the database at ")
    assert "run `caldec migrate`" in lines[0] and "Traceback" not in result.output


def test_caldec_serve_on_a_postgresql_database_that_does_not_exist_says_createdb(
    monkeypatch: pytest.MonkeyPatch, database_url: str
) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("a PostgreSQL server's missing database")
    missing = database_url.rsplit("/", 1)[0] + "/caldec_never_created"
    monkeypatch.setenv("CALDEC_DATABASE_URL", missing)
    result = CliRunner().invoke(cli, ["serve", "--port", "1"])
    assert result.exit_code == 1 and "createdb" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1
