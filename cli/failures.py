"""Expected failures of a command as one line on stderr and a non-zero exit code.

A command that cannot do its work for a reason the user can fix (no tables yet, a server or a
database that does not answer, an unknown policy, a bad value, a missing file) ends with
``caldec: error: <what and what to do>`` and exit code 1, not a traceback; ``--debug``
(anywhere on the command line) shows the traceback as well. Anything else is a bug and keeps
its traceback.

Also: a command that finds no SQLite file at ``CALDEC_DATABASE_URL`` says where it creates
one (the default path is relative to the working directory, so a command run from elsewhere
would otherwise silently start an empty database), and removes the empty file again when it
fails.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import httpx
from sqlalchemy.engine import make_url
from sqlalchemy.exc import (
    ArgumentError,
    InterfaceError,
    NoSuchModuleError,
    OperationalError,
    ProgrammingError,
)

from caldec.models.errors import ModelError
from caldec.service.core.errors import ServiceError

# SQLite's "no such table", PostgreSQL's 42P01 "relation ... does not exist"
MISSING_TABLE = ("no such table", "undefinedtable")
DATABASE_ERRORS = (OperationalError, ProgrammingError, InterfaceError)  # not integrity errors
# failures a user can fix, with the message they get
EXPECTED: tuple[type[BaseException], ...] = (
    ModelError,
    ServiceError,
    ValueError,
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
    httpx.HTTPError,
    *DATABASE_ERRORS,
    ArgumentError,
    NoSuchModuleError,
)


def describe(exc: BaseException, database_url: str) -> str | None:
    """The one line for an expected failure, ``None`` for a bug."""
    if isinstance(exc, DATABASE_ERRORS):
        text = _first_line(exc.orig if exc.orig is not None else exc)
        where = _safe(database_url)
        kind = type(exc.orig).__name__.lower()
        lowered = f"{text.lower()} {kind}"
        missing = any(marker in lowered for marker in MISSING_TABLE) or (
            "relation" in lowered and "does not exist" in lowered
        )
        if missing:
            return f"the database {where} has no caldec tables: run `caldec migrate` first ({text})"
        return f"cannot use the database {where}: {text}"
    if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout):
        url = _request_url(exc)
        return f"cannot reach {url}: {exc} (is `caldec serve` running there?)"
    if isinstance(exc, httpx.HTTPStatusError):
        body = _first_line(exc.response.text)[:300]
        return f"{exc.request.url} answered {exc.response.status_code}: {body}"
    if isinstance(exc, httpx.HTTPError):
        return f"HTTP request to {_request_url(exc)} failed: {exc}"
    if isinstance(exc, ServiceError):
        return exc.message
    if isinstance(exc, ModuleNotFoundError):  # an optional part of the install is missing
        from caldec.service.core.extras import missing_extra, needs_extra_message

        return needs_extra_message(exc) if missing_extra(exc) is not None else None
    if isinstance(exc, ArgumentError | NoSuchModuleError):
        return f"CALDEC_DATABASE_URL is not a database URL this install can use: {exc}"
    if isinstance(exc, FileNotFoundError | IsADirectoryError | NotADirectoryError):
        name = exc.filename if getattr(exc, "filename", None) else str(exc)
        return f"{exc.strerror or 'cannot open'}: {name}" if exc.strerror else str(exc)
    if isinstance(exc, EXPECTED) or _named_failure(exc):
        return _first_line(exc) or type(exc).__name__
    return None


def _first_line(value: object) -> str:
    lines = str(value).strip().splitlines()
    return lines[0] if lines else ""


def _named_failure(exc: BaseException) -> bool:
    """The experiments' own expected failures (imported only once something failed)."""
    try:
        from caldec.experiments.bandits.replay import ReplayError
        from caldec.experiments.inventory.arms import ArmError
        from caldec.experiments.inventory.runlog import ReplayError as InventoryReplayError
    except ImportError:  # a light install without the experiments: not one of theirs
        return False
    return isinstance(exc, ReplayError | ArmError | InventoryReplayError)


def _request_url(exc: httpx.HTTPError) -> str:
    try:
        return str(exc.request.url)
    except RuntimeError:  # no request attached
        return "the server"


def _safe(url: str) -> str:
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return url


def sqlite_file(url: str) -> Path | None:
    """The file of a SQLite URL (``None`` for other databases and in-memory ones)."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        return None
    if not parsed.drivername.startswith("sqlite") or parsed.database in (None, "", ":memory:"):
        return None
    return Path(parsed.database).resolve()


def run(app: Callable[[], object], argv: list[str], database_url: Callable[[], str]) -> None:
    """Run the command line ``app`` with ``argv``'s ``--debug`` taken out, as described above."""
    debug = "--debug" in argv
    if debug:
        argv[:] = [a for a in argv if a != "--debug"]
    url = _url_or_default(database_url)
    db_file = sqlite_file(url)
    existed = db_file is None or db_file.exists()
    failed = True
    try:
        app()
        failed = False
    except SystemExit as done:
        failed = done.code not in (0, None)
        raise
    except Exception as exc:
        message = describe(exc, url)
        if message is None or debug:
            raise
        print(f"caldec: error: {message}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        _report_new_file(db_file, existed, failed)


def _has_tables(db_file: Path) -> bool:
    import sqlite3

    try:
        with sqlite3.connect(db_file) as conn:
            return bool(conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0])
    except sqlite3.Error:
        return True  # not ours to judge: leave it


def _url_or_default(database_url: Callable[[], str]) -> str:
    try:
        return database_url()
    except Exception:  # bad settings: the command itself says what is wrong
        return ""


def _report_new_file(db_file: Path | None, existed: bool, failed: bool) -> None:
    if db_file is None or existed or not db_file.exists():
        return
    if failed and not _has_tables(db_file):
        # an empty file left by a failed command would look like a database next time
        for leftover in (db_file, Path(f"{db_file}-wal"), Path(f"{db_file}-shm")):
            leftover.unlink(missing_ok=True)
        return
    print(
        f"caldec: note: created a new SQLite database at {db_file} (CALDEC_DATABASE_URL sets "
        "another)",
        file=sys.stderr,
    )
