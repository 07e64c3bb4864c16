"""How several server processes share one database: one learner, ordered reward writes.

``single`` (the default): one process serves, learns from every reward as it is logged, refits
and snapshots. ``elected`` (``caldec serve --workers N`` sets it): every process serves
decisions and logs rewards, and exactly one of them, the holder of the *learner lock*, applies
the logged rewards to the model, settles reward windows, refits and publishes new model
versions; the others load each newly published version. When the learner dies its lock goes
with it and another process takes over on its next pass.

- PostgreSQL: the learner lock is a session advisory lock held on a connection of its own;
  reward writes take a per-policy transaction advisory lock, so a policy's rewards commit in
  the order of their ids and the learner, reading ``id > position``, never skips one.
- SQLite: the learner lock is an exclusive ``flock`` on ``<database file>.learner``; SQLite
  lets one writer in at a time, and the ordering lock is a ``flock`` on ``<file>.writes``.
"""

from __future__ import annotations

import fcntl
import logging
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from sqlalchemy import text
from sqlalchemy.engine import Connection, Engine, make_url
from sqlalchemy.orm import Session

log = logging.getLogger("caldec.coordination")

LOCK_NAMESPACE = 0x0CA1DEC  # the first key of caldec's two-key advisory locks
LEARNER_KEY = 0


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (``None`` for in-memory databases or other dialects)."""
    parsed = make_url(url)
    if not parsed.drivername.startswith("sqlite"):
        return None
    database = parsed.database or ""
    if database in ("", ":memory:") or database.startswith("file:"):
        return None
    return Path(database).resolve()


class LearnerLock:
    """Held by at most one process per database at a time."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._conn: Connection | None = None
        self._file: IO[bytes] | None = None
        self._path = sqlite_file(str(engine.url))
        if engine.dialect.name == "sqlite" and self._path is None:
            raise ValueError("several workers need a SQLite database file, not an in-memory one")

    @property
    def held(self) -> bool:
        return self._conn is not None or self._file is not None

    def try_acquire(self) -> bool:
        if self.held:
            return True
        if self._path is not None:
            handle = open(f"{self._path}.learner", "ab")  # noqa: SIM115 - held while learner
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.close()
                return False
            self._file = handle
            return True
        conn = self.engine.connect()
        try:
            got = bool(
                conn.execute(
                    text("SELECT pg_try_advisory_lock(:ns, :key)"),
                    {"ns": LOCK_NAMESPACE, "key": LEARNER_KEY},
                ).scalar()
            )
            conn.commit()
        except Exception:
            conn.close()
            raise
        if not got:
            conn.close()
            return False
        self._conn = conn
        return True

    def still_held(self) -> bool:
        """False when the lock's connection has gone (the server then released the lock)."""
        if self._file is not None:
            return True
        if self._conn is None:
            return False
        try:
            self._conn.execute(text("SELECT 1"))
            self._conn.commit()
            return True
        except Exception:
            log.warning("the learner lock's connection is gone; stepping down")
            self.release()
            return False

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None
        if self._conn is not None:
            try:
                self._conn.invalidate()  # a dropped connection ends the session and its lock
            finally:
                self._conn.close()
                self._conn = None


def lock_policy(session: Session, policy_id: int) -> None:
    """PostgreSQL: hold the policy's ordering lock until this transaction ends (no-op on
    SQLite, which lets one writer in at a time)."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(
            text("SELECT pg_advisory_xact_lock(:ns, :key)"),
            {"ns": LOCK_NAMESPACE, "key": policy_id + 1},
        )


class Coordination:
    """The mode of this process and the lock that orders reward writes per policy."""

    def __init__(self, engine: Engine, mode: str = "single") -> None:
        if mode not in ("single", "elected"):
            raise ValueError(f"unknown coordination mode {mode!r}")
        self.mode = mode
        self.dialect = engine.dialect.name
        path = sqlite_file(str(engine.url))
        self._writes_path = None if path is None or mode == "single" else Path(f"{path}.writes")
        self.learner = LearnerLock(engine) if mode == "elected" else None

    @property
    def elected(self) -> bool:
        return self.mode == "elected"

    @property
    def learns_inline(self) -> bool:
        """Single mode: the process that logs a reward applies it at once."""
        return self.mode == "single"

    @contextmanager
    def ordering(self, session: Session, policy_ids: Iterable[int]) -> Iterator[None]:
        """Hold while writing a policy's rewards or versions, until after the commit."""
        ids = sorted(set(policy_ids))
        if self.dialect == "postgresql":
            for policy_id in ids:  # released by the transaction's commit or rollback
                lock_policy(session, policy_id)
            yield
            return
        if not ids:
            yield
            return
        with self.sqlite_writes():
            yield

    @contextmanager
    def sqlite_writes(self, wait: bool = True) -> Iterator[None]:
        """SQLite under several processes: one writer at a time, queued on a ``flock`` that
        wakes the next at once (SQLite's own busy handler polls, sleeping up to 100 ms).
        ``wait=False`` (the event loop's group commit) raises ``BlockingIOError`` instead of
        waiting while another process writes."""
        if self._writes_path is None:
            yield
            return
        with open(self._writes_path, "ab") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)
