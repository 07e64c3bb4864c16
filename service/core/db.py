"""Engine, session factory and the declarative base shared by every domain's tables."""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

import orjson
from sqlalchemy import BigInteger, Integer, MetaData, create_engine, event, insert, text
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

# A 64-bit key on PostgreSQL; SQLite's INTEGER PRIMARY KEY (the rowid) on SQLite.
BigIntKey = BigInteger().with_variant(Integer(), "sqlite")


def utcnow() -> datetime:
    """The time every row is stamped with (timezone-aware UTC)."""
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def dumps(value: Any) -> str:
    """JSON columns through orjson (a 50-float context: ~3 us instead of ~25 us); anything
    orjson refuses goes through the standard library as before."""
    try:
        return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY).decode()
    except TypeError:
        return json.dumps(value)


_ID_PREFIX = int.from_bytes(os.urandom(8), "big")
_ID_COUNTER = itertools.count(int.from_bytes(os.urandom(4), "big"))


def new_event_id() -> str:
    """A 32-hex-digit event id: 64 random bits drawn once per process, then a counter.
    (``uuid4`` asks the kernel for randomness per call: ~25 us here, a tenth of a decision.)"""
    return f"{_ID_PREFIX:016x}{next(_ID_COUNTER) & 0xFFFFFFFFFFFFFFFF:016x}"


def make_engine(
    url: str, *, sqlite_synchronous: str = "FULL", timeout: float | None = None
) -> Engine:
    """Create the engine; SQLite files get WAL, foreign keys and a busy timeout.

    ``timeout`` (seconds; the server's ``CALDEC_DB_TIMEOUT_SECONDS``) bounds every wait on the
    database, so a stalled one becomes an error the handlers turn into 503: SQLite's busy
    timeout; PostgreSQL's ``statement_timeout``, ``lock_timeout`` and connect timeout; the
    pool's checkout wait. ``None`` (the CLI, migrations): SQLite waits 30 s, PostgreSQL for
    ever. SQL parameters never reach logs or error messages (``hide_parameters``).
    """
    if url.startswith("sqlite"):
        busy_ms = 30_000 if timeout is None else max(1, int(timeout * 1000))
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": busy_ms / 1000},
            json_serializer=dumps,
            hide_parameters=True,
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _: Any) -> None:
            cursor = dbapi_conn.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute(f"PRAGMA synchronous={sqlite_synchronous}")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute(f"PRAGMA busy_timeout={busy_ms}")
            cursor.close()

        return engine
    options: dict[str, Any] = {}
    if timeout is not None:
        ms = max(1, int(timeout * 1000))
        options["connect_args"] = {
            "options": f"-c statement_timeout={ms} -c lock_timeout={ms}",
            "connect_timeout": max(1, math.ceil(timeout)),
        }
        options["pool_timeout"] = timeout
    return create_engine(
        url,
        pool_pre_ping=True,
        pool_size=10,
        max_overflow=20,
        json_serializer=dumps,
        hide_parameters=True,
        **options,
    )


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that rolls back on any error and always closes."""
    session = factory()
    try:
        yield session
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def insert_event_row(
    factory: sessionmaker[Session], table: Any, row: dict[str, Any], event_id: str
) -> None:
    """Commit ``row`` with a Core insert (the hot path skips the ORM's unit of work, about half
    the cost); a taken ``event_id`` is a 409 and writes nothing."""
    from caldec.service.core.errors import Conflict

    with session_scope(factory) as session:
        try:
            session.execute(insert(table), [row])
            session.commit()
        except IntegrityError as exc:
            session.rollback()
            raise Conflict(f"event_id {event_id!r} was already used") from exc


def database_answers(engine: Engine) -> bool:
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        return True
    except Exception:
        return False
