"""Shared fixtures: real SQLite files and throwaway PostgreSQL databases.

PostgreSQL tests run when CALDEC_TEST_POSTGRES_URL points at a server (``.ci/run`` sets it).
Without it they skip with a message, except under CI=true, where a missing or unreachable
server fails them.
"""

from __future__ import annotations

import importlib.abc
import os
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from caldec.service.migrate import upgrade

PG_ENV = "CALDEC_TEST_POSTGRES_URL"


class _NoOldTopLevelNames(importlib.abc.MetaPathFinder):
    """Installed, the folders are ``caldec.models`` and so on, and nothing named ``models`` or
    ``service`` exists; in the repository they would still import from the working directory.
    Refusing them here makes a module found by an old name (a string, say) fail in the tests,
    as it would for a user."""

    OLD = frozenset({"models", "service", "experiments", "migrations", "cli"})

    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name.split(".")[0] in self.OLD:
            raise ModuleNotFoundError(f"import caldec.{name}, not {name}", name=name)
        return None


sys.meta_path.insert(0, _NoOldTopLevelNames())

# Property tests draw the same examples on every run, so CI cannot flake on a rare draw;
# HYPOTHESIS_PROFILE=explore searches afresh.
hypothesis_settings.register_profile("ci", derandomize=True, deadline=None)
hypothesis_settings.register_profile("explore", deadline=None)
hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def _ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.fixture(scope="session")
def postgres_server() -> str:
    """URL of the PostgreSQL server's admin database, or skip (fail under CI)."""
    url = os.environ.get(PG_ENV)
    if not url:
        message = f"{PG_ENV} is not set: PostgreSQL tests need a server"
        if _ci():
            pytest.fail(message + " (required when CI=true)")
        pytest.skip(message)
    try:
        engine = create_engine(url)
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as exc:  # pragma: no cover - depends on the machine
        message = f"PostgreSQL at {url} does not answer: {exc}"
        if _ci():
            pytest.fail(message)
        pytest.skip(message)
    return url


@pytest.fixture
def postgres_url(postgres_server: str) -> Iterator[str]:
    """A throwaway database on the server, dropped after the test."""
    with throwaway_postgres(postgres_server) as url:
        yield url


@contextmanager
def throwaway_postgres(postgres_server: str, prefix: str = "caldec_test") -> Iterator[str]:
    """Create a database on the server for the block, and drop it afterwards."""
    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(postgres_server, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(postgres_server).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'caldec.db'}"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest) -> str:
    """An empty database of each kind."""
    if request.param == "sqlite":
        return str(request.getfixturevalue("sqlite_url"))
    return str(request.getfixturevalue("postgres_url"))


@pytest.fixture
def migrated_url(database_url: str) -> str:
    upgrade(database_url)
    return database_url
