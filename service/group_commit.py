"""Group commit: many requests' rows inserted and committed in one transaction.

A request hands its row to ``GroupCommitter.submit`` and awaits the returned future; one writer
thread takes every row waiting at that moment, inserts them with one ``executemany`` and commits
once, then resolves the futures. So each answer still goes out only after its row is durable,
but concurrent requests share a commit (one fsync) instead of queueing for one each.

A unique-key clash in a batch is retried row by row, so only the clashing request fails (409);
a database error fails every request of that batch (503, see ``service.errors``).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from sqlalchemy import insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.db import session_scope

log = logging.getLogger("caldec.group_commit")

Item = tuple[dict[str, Any], Future[None]]


class GroupCommitter:
    """One writer thread per table; ``submit`` is safe from any thread."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        table: Any,
        *,
        max_batch: int = 512,
        on_conflict: Callable[[dict[str, Any]], Exception],
        name: str = "caldec-group-commit",
    ) -> None:
        self.factory = factory
        self.table = table
        self.max_batch = max_batch
        self.on_conflict = on_conflict
        self._queue: queue.SimpleQueue[Item | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._started = False
        self.batches = 0
        self.rows = 0

    def start(self) -> None:
        self._thread.start()
        self._started = True

    def stop(self) -> None:
        if self._started:
            self._queue.put(None)
            self._thread.join(timeout=30)
            self._started = False

    def submit(self, row: dict[str, Any]) -> Future[None]:
        future: Future[None] = Future()
        self._queue.put((row, future))
        return future

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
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
            self._write(batch)
            if stopping:
                return

    def _write(self, batch: list[Item]) -> None:
        try:
            with session_scope(self.factory) as session:
                try:
                    session.execute(insert(self.table), [row for row, _ in batch])
                    session.commit()
                except IntegrityError:
                    session.rollback()
                    self._one_by_one(session, batch)
                    return
        except Exception as exc:  # the database is away: every request of the batch fails
            for _, future in batch:
                future.set_exception(exc)
            return
        self.batches += 1
        self.rows += len(batch)
        for _, future in batch:
            future.set_result(None)

    def _one_by_one(self, session: Session, batch: list[Item]) -> None:
        for row, future in batch:
            try:
                session.execute(insert(self.table), [row])
                session.commit()
            except IntegrityError:
                session.rollback()
                future.set_exception(self.on_conflict(row))
                continue
            except Exception as exc:
                session.rollback()
                future.set_exception(exc)
                continue
            future.set_result(None)
