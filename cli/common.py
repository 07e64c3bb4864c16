"""Helpers every command group shares."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from caldec.service.core.settings import Settings

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker


def csv_list(value: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [v.strip() for v in value.split(",") if v.strip()]


def search_dirs(extra: list[Path] | None) -> list[Path]:
    """``--data-dir`` folders, then ``CALDEC_DATA_DIR``."""
    return [*(extra or []), Settings().data_dir]


def error_line(message: str) -> str:
    """``message`` as one ``caldec: error: ...`` line, as ``cli/failures.py`` writes them."""
    return f"caldec: error: {' '.join(message.split())}"


def fail(message: str, code: int = 2) -> typer.Exit:
    """Exit ``code`` after ``error_line(message)`` on stderr."""
    typer.echo(error_line(message), err=True)
    return typer.Exit(code)


@contextmanager
def service_errors(code: int = 2) -> Iterator[None]:
    """A refused service call (``ServiceError``) is its message on stderr and exit ``code``."""
    from caldec.service.core.errors import ServiceError

    try:
        yield
    except ServiceError as exc:
        typer.echo(exc.message, err=True)
        raise typer.Exit(code) from exc


@contextmanager
def database() -> Iterator[sessionmaker[Session]]:
    """The one session factory of every command: on ``CALDEC_DATABASE_URL``, disposed after
    the command; a database that does not answer is a one-line error, not a traceback."""
    from caldec.service.core.db import database_answers, make_engine, make_session_factory

    settings = Settings()
    engine = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
    try:
        if not database_answers(engine):
            where = engine.url.render_as_string()
            raise fail(f"cannot use the database at {where}: it does not answer", 1)
        yield make_session_factory(engine)
    finally:
        engine.dispose()
