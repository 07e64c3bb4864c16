"""Run Alembic migrations programmatically (``caldec migrate``, ``make run``, the tests)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine


def script_location() -> Path:
    """The ``migrations`` package's folder, found without importing it: the migrations sit
    above the service (they import its tables), so the service only points Alembic at them."""
    spec = importlib.util.find_spec("caldec.migrations")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the migrations package is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def alembic_config(database_url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(script_location()))
    config.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return config


def upgrade(database_url: str, revision: str = "head") -> None:
    """Bring the database at ``database_url`` up to ``revision``."""
    command.upgrade(alembic_config(database_url), revision)


def schema_problem(engine: Engine) -> str | None:
    """Why the database behind ``engine`` cannot be served as it is, in one line naming the
    fix; None when it can. A database with no caldec schema, or at a revision older than this
    caldec's newest, cannot (its rows may be read differently until migrated: migration 0010,
    say, writes parameters in that older rows lacked); one at a revision this caldec does not
    know is newer, and served (a rolling deploy migrates first)."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    with engine.connect() as connection:
        current = set(MigrationContext.configure(connection).get_current_heads())
    script = ScriptDirectory(str(script_location()))
    where = engine.url.render_as_string()
    if not current:
        return f"the database at {where} has no caldec tables: run `caldec migrate` first"
    known = {revision.revision for revision in script.walk_revisions()}
    head = script.get_current_head()
    if current <= known and head not in current:
        return (
            f"the database at {where} is at revision {', '.join(sorted(current))}, this caldec "
            f"needs {head}: run `caldec migrate` first"
        )
    return None
