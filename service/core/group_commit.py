"""Group commit: many requests' rows inserted and committed in one transaction.

A request awaits ``GroupCommitter.write(row)``. The rows that are waiting at one moment are
inserted with one ``executemany`` and committed once, then their requests are woken together.
So each answer still goes out only after its row is durable, but concurrent requests share a
commit (one fsync) instead of queueing for one each.

Two ways to run the writes, chosen by ``CALDEC_DECISION_LOG`` through
``service.bandits.decision_log.decision_log_mode``: ``auto`` (the default) is ``inline`` on
SQLite and ``thread`` on PostgreSQL; ``off`` uses no group commit (one transaction per
decision in the thread pool).

- ``inline``: on the event loop itself, ``wait_seconds`` after the first row of a batch arrived
  (``CALDEC_DECISION_LOG_WAIT_MS``, 2 ms: a commit costs ~0.2 ms of fsync plus ~0.1 ms of
  Python whatever the batch, so fuller batches are cheaper per decision).
  No thread hand-offs and no GIL contention: the cheapest per decision, but the loop waits for
  the commit (on SQLite never for a lock: a locked file puts the batch back and retries). What
  ``auto`` picks on SQLite, where a commit is a local fsync.
- ``thread``: one writer thread takes every row waiting (after the same wait), writes and
  commits while the loop goes on, then wakes the batch with a single ``call_soon_threadsafe``.
  What ``auto`` picks on PostgreSQL, where a commit waits on the network and a stalled server
  must not stall the loop.

On SQLite the rows go straight to the driver's ``executemany`` through each column's own
SQLAlchemy bind processor (the stored text is what the ORM writes and reads), which skips
SQLAlchemy's per-statement work: a third of a small batch's cost.

A unique-key clash in a batch is retried row by row, so only the clashing request fails (409);
a database error fails every request of that batch (503, see ``service.core.errors``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

from sqlalchemy import insert
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError

from caldec.service.core.errors import DatabaseUnavailable, InvalidInput

log = logging.getLogger("caldec.group_commit")
_BUSY = object()  # SQLite was locked and nothing was written (inline mode retries)
_BUSY_RETRY_SECONDS = 0.005

Item = tuple[dict[str, Any], "asyncio.Future[None]"]


def _settle(batch: list[Item], errors: dict[int, BaseException]) -> None:
    """Runs on the event loop: wake every request of a written batch."""
    for i, (_, future) in enumerate(batch):
        if future.done():  # the request was cancelled (its client went away)
            continue
        error = errors.get(i)
        if error is None:
            future.set_result(None)
        else:
            future.set_exception(error)


class GroupCommitter:
    """Batches inserts into ``table``; ``write`` is awaited on the server's event loop."""

    def __init__(
        self,
        engine: Engine,
        table: Any,
        *,
        mode: str = "inline",
        wait_seconds: float = 0.002,
        max_batch: int = 1024,
        on_conflict: Callable[[dict[str, Any]], Exception],
        serialize: Callable[[bool], AbstractContextManager[Any]] = nullcontext,
        name: str = "caldec-group-commit",
        timeout: float = 2.0,
    ) -> None:
        if mode not in ("inline", "thread"):
            raise ValueError(f"unknown group-commit mode {mode!r}")
        self.engine = engine
        self.table = table
        self.statement = insert(table)
        self.mode = mode
        self.wait_seconds = wait_seconds
        self.max_batch = max_batch
        self.on_conflict = on_conflict
        # held around each SQLite batch (several processes); called with whether to wait
        self.serialize = serialize
        self.timeout = timeout  # the longest a request waits for its row (then 503)
        self._busy_ms = max(1, int(timeout * 1000))
        self.retries = 0  # inline SQLite batches put back because the database was locked
        self.batches = 0
        self.rows = 0
        self._conn: Connection | None = None
        self._raw: Any = None  # SQLite: a DBAPI connection of the engine's pool
        self._columns = [c for c in table.columns if not (c.primary_key and c.autoincrement)]
        self._processors = [c.type._cached_bind_processor(engine.dialect) for c in self._columns]
        names = ", ".join(c.name for c in self._columns)
        marks = ", ".join("?" for _ in self._columns)
        self._raw_sql = f"INSERT INTO {table.name} ({names}) VALUES ({marks})"
        self._pending: list[Item] = []
        self._deadline = 0.0  # inline: when the oldest pending row has waited ``timeout``
        self._busy_wait = True  # SQLite: whether the writer's connection waits for locks
        self._queue: queue.SimpleQueue[Item | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> None:
        if self.mode == "thread":
            self._thread.start()

    def stop(self) -> None:
        if self.mode == "thread" and self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout=30)
        self._close()

    async def write(self, row: dict[str, Any]) -> None:
        """Return once ``row`` is committed; raises what its insert raised, or
        ``DatabaseUnavailable`` when the database has not taken it within ``timeout``."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        if self.mode == "thread":
            self._queue.put((row, future))
        else:
            if not self._pending:
                self._deadline = loop.time() + self.timeout
                loop.call_later(self.wait_seconds, self._flush_inline)
            self._pending.append((row, future))
        # the database's own timeouts end a stalled write first; this bounds the rest (one
        # timer, cheaper than asyncio.wait_for on the hot path)
        expiry = loop.call_later(self.timeout + 1.0, self._expire, future)
        try:
            await future
        finally:
            expiry.cancel()

    def _expire(self, future: asyncio.Future[None]) -> None:
        # inline: a row still pending is dropped, so the 503 means it was not written (in
        # thread mode the writer may hold it already: a same-id retry can then be a 409)
        self._pending = [item for item in self._pending if item[1] is not future]
        if not future.done():
            future.set_exception(
                DatabaseUnavailable(
                    f"the decision log did not commit within {self.timeout:g} s; retry shortly"
                )
            )

    # ------------------------------------------------------------------ inline
    def _flush_inline(self) -> None:
        """Write what is pending. On SQLite the writes never wait for a lock (busy timeout 0):
        a locked database puts the batch back and tries again a little later, so the event
        loop keeps serving, until the oldest row has waited ``timeout`` (then 503)."""
        loop = asyncio.get_running_loop()
        while self._pending:
            batch = self._pending[: self.max_batch]
            del self._pending[: self.max_batch]
            errors = self._write(batch, wait=False)
            if errors is _BUSY:
                if loop.time() < self._deadline:
                    self.retries += 1
                    self._pending[:0] = batch
                    loop.call_later(_BUSY_RETRY_SECONDS, self._flush_inline)
                    return
                busy = DatabaseUnavailable("the database stayed locked; retry shortly")
                errors = dict.fromkeys(range(len(batch)), busy)
            assert isinstance(errors, dict)
            _settle(batch, errors)
        self._deadline = loop.time() + self.timeout

    # ------------------------------------------------------------------ thread
    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            if self.wait_seconds > 0:
                time.sleep(self.wait_seconds)  # let the batch fill (the loop runs meanwhile)
            batch = [first]
            stopping = False
            while len(batch) < self.max_batch:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stopping = True
                    break
                batch.append(item)
            errors = self._write(batch)
            by_loop: dict[asyncio.AbstractEventLoop, list[int]] = {}
            for i, (_, future) in enumerate(batch):
                by_loop.setdefault(future.get_loop(), []).append(i)
            for loop, indices in by_loop.items():
                part = [batch[i] for i in indices]
                mine = {k: errors[i] for k, i in enumerate(indices) if i in errors}
                try:
                    loop.call_soon_threadsafe(_settle, part, mine)
                except RuntimeError:  # that loop has closed: nobody waits any more
                    log.debug("event loop closed before a batch was settled")
            if stopping:
                return

    # ------------------------------------------------------------------ writes
    def _connection(self) -> Connection:
        """One connection kept for the writes (no session or pool checkout per batch)."""
        if self._conn is None or self._conn.closed or self._conn.invalidated:
            self._close()
            self._conn = self.engine.connect()
        return self._conn

    def _close(self) -> None:
        if self._raw is not None:
            try:
                if not self._busy_wait:  # back to the pool as it came: waiting for locks
                    self._raw.cursor().execute(f"PRAGMA busy_timeout={self._busy_ms}")
                    self._busy_wait = True
                self._raw.close()
            except Exception:
                log.debug("closing the group-commit connection failed", exc_info=True)
            self._raw = None
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # already broken: nothing to release
                log.debug("closing the group-commit connection failed", exc_info=True)
            self._conn = None

    def _write(self, batch: list[Item], *, wait: bool = True) -> Any:
        """Insert and commit ``batch``; the errors by position (empty when all went in), or
        ``_BUSY`` (SQLite, ``wait=False``: locked, nothing written)."""
        if self.engine.dialect.name == "sqlite":
            return self._write_sqlite(batch, wait=wait)
        try:
            conn = self._connection()
            try:
                conn.execute(self.statement, [row for row, _ in batch])
                conn.commit()
            except (IntegrityError, DataError):
                # a clash or one row the database refuses: only those requests fail
                conn.rollback()
                errors = self._one_by_one(conn, batch)
            else:
                errors = {}
        except Exception as exc:  # the database is away: every request of the batch fails
            if isinstance(exc, DBAPIError) and exc.connection_invalidated:
                self._conn = None
            else:
                self._close()
            return dict.fromkeys(range(len(batch)), exc)
        self.batches += 1
        self.rows += len(batch) - len(errors)
        return errors

    def _params(self, row: dict[str, Any]) -> tuple[Any, ...]:
        return tuple(
            value if proc is None or value is None else proc(value)
            for value, proc in (
                (row.get(c.name), p) for c, p in zip(self._columns, self._processors, strict=True)
            )
        )

    def _write_sqlite(self, batch: list[Item], *, wait: bool = True) -> Any:
        import sqlite3

        errors: dict[int, BaseException] = {}
        try:
            if self._raw is None:
                self._raw = self.engine.raw_connection()
                self._busy_wait = True
            raw = self._raw
            if self._busy_wait != wait:  # inline: never wait for a lock on the event loop
                raw.cursor().execute(f"PRAGMA busy_timeout={self._busy_ms if wait else 0}")
                self._busy_wait = wait
            params = [self._params(row) for row, _ in batch]
            try:
                with self.serialize(wait):
                    raw.cursor().executemany(self._raw_sql, params)
                    raw.commit()
            except sqlite3.IntegrityError:
                raw.rollback()
                errors = self._sqlite_one_by_one(raw, batch, wait)
            except (sqlite3.OperationalError, BlockingIOError) as exc:
                # locked (SQLite's lock, or another worker's on the ordering file): nothing
                # was written; inline puts the batch back
                if wait or not (isinstance(exc, BlockingIOError) or _is_busy(exc)):
                    raise
                raw.rollback()
                return _BUSY
        except sqlite3.Error as exc:  # locked or broken: every request of the batch fails
            self._close()
            wrapped = DBAPIError.instance(self._raw_sql, None, exc, sqlite3.Error)
            return dict.fromkeys(range(len(batch)), wrapped)
        self.batches += 1
        self.rows += len(batch) - len(errors)
        return errors

    def _sqlite_one_by_one(self, raw: Any, batch: list[Item], wait: bool) -> dict[int, Any]:
        """After a clash: each row on its own, so only the clashing ones fail (409); a row that
        meets a lock here fails alone (503) and the rows already committed stay committed."""
        import sqlite3

        errors: dict[int, BaseException] = {}
        for i, (row, _) in enumerate(batch):
            try:
                with self.serialize(wait):
                    raw.cursor().execute(self._raw_sql, self._params(row))
                    raw.commit()
            except sqlite3.IntegrityError:
                raw.rollback()
                errors[i] = self.on_conflict(row)
            except (sqlite3.OperationalError, BlockingIOError):
                raw.rollback()
                errors[i] = DatabaseUnavailable("the database is locked; retry shortly")
        return errors

    def _one_by_one(self, conn: Connection, batch: list[Item]) -> dict[int, BaseException]:
        """Each row on its own: a clash is that row's 409, a value the database refuses that
        row's 422, a database that stops answering that row's 503; committed rows stay."""
        errors: dict[int, BaseException] = {}
        for i, (row, _) in enumerate(batch):
            try:
                conn.execute(self.statement, [row])
                conn.commit()
            except IntegrityError:
                conn.rollback()
                errors[i] = self.on_conflict(row)
            except DataError as exc:
                conn.rollback()
                errors[i] = InvalidInput(
                    f"the database refused this decision: {_first_line(exc.orig)}"
                )
            except DBAPIError as exc:
                with contextlib.suppress(Exception):
                    conn.rollback()
                errors[i] = exc
        return errors


def _first_line(error: object) -> str:
    return str(error).splitlines()[0][:200] if str(error) else type(error).__name__


def _is_busy(exc: Exception) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text
