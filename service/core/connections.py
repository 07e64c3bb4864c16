"""Connection limits of ``caldec serve``: idle and slow connections cannot exhaust the process.

uvicorn's own HTTP protocol keeps a connection that never sends a byte (or drips its headers)
open for ever, so 20,000 of them exhaust the file descriptors and the server stops accepting
anyone. ``GuardedH11Protocol`` adds, per process:

- a **header deadline**: a request's headers must have arrived within
  ``CALDEC_HEADER_TIMEOUT_SECONDS`` of its first byte (of the connection, for the first one);
  otherwise the connection is closed. The body has its own deadline (``body_limit.py``, 408).
- a **connection cap**: at most ``CALDEC_MAX_CONNECTIONS`` open; a new connection beyond it
  closes the connection that has been idle longest (no request in flight), so a flood of idle
  connections rotates out and a real client (``/livez``) still gets in. When every connection
  is busy the new one is closed.

``quiet_accept_errors`` rate-limits asyncio's "socket.accept() out of system resource" log
line, which otherwise repeats thousands of times a second while descriptors are exhausted.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from collections import OrderedDict
from typing import Any, ClassVar

from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("caldec.connections")


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline and a connection cap."""

    max_connections: ClassVar[int] = 1000
    header_timeout: ClassVar[float] = 10.0
    _idle: ClassVar[OrderedDict[GuardedH11Protocol, None]] = OrderedDict()
    _configured: ClassVar[bool] = False
    evicted: ClassVar[int] = 0

    @classmethod
    def configure(cls, max_connections: int, header_timeout: float) -> None:
        cls.max_connections, cls.header_timeout = max_connections, header_timeout
        cls._configured = True

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        if not GuardedH11Protocol._configured:  # a spawned worker: read the settings once
            from caldec.service.core.settings import Settings

            settings = Settings()
            GuardedH11Protocol.configure(settings.max_connections, settings.header_timeout_seconds)
        self._deadline: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm()
        idle = GuardedH11Protocol._idle
        idle[self] = None
        if len(self.connections) > self.max_connections:
            oldest = next((c for c in idle if c is not self), None)
            victim = oldest if oldest is not None else self
            GuardedH11Protocol.evicted += 1
            victim._close()

    def data_received(self, data: bytes) -> None:
        if self._deadline is None and (self.cycle is None or self.cycle.response_complete):
            self._arm()  # the first bytes of a new request: its headers have a deadline
        super().data_received(data)
        if self.cycle is not None and not self.cycle.response_complete:
            self._disarm()  # headers complete, a request in flight: not idle
            GuardedH11Protocol._idle.pop(self, None)

    def on_response_complete(self) -> None:
        super().on_response_complete()  # may start a pipelined request already
        if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
            idle = GuardedH11Protocol._idle
            idle.pop(self, None)
            idle[self] = None  # the newest idle connection

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        GuardedH11Protocol._idle.pop(self, None)
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(self.header_timeout, self._close)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _close(self) -> None:
        self._disarm()
        GuardedH11Protocol._idle.pop(self, None)
        if not self.transport.is_closing():
            self.transport.close()


class _RateLimited(logging.Filter):
    """Pass one record per ``interval`` seconds for messages starting with ``prefix``."""

    def __init__(self, prefix: str, interval: float = 10.0) -> None:
        super().__init__()
        self.prefix, self.interval = prefix, interval
        self.last = 0.0
        self.suppressed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if not str(record.msg).startswith(self.prefix):
            return True
        now = time.monotonic()
        if now - self.last < self.interval:
            self.suppressed += 1
            return False
        if self.suppressed:
            record.msg = f"{record.msg} ({self.suppressed} more like it suppressed)"
        self.last, self.suppressed = now, 0
        return True


_ACCEPT_FILTER = _RateLimited("socket.accept() out of system resource")


def quiet_accept_errors() -> None:
    """Install the rate limit on asyncio's logger (idempotent)."""
    logging.getLogger("asyncio").addFilter(_ACCEPT_FILTER)


def raise_file_limit() -> int:
    """Raise the soft limit on open files to the hard limit; returns the new soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            log.debug("could not raise the open-file limit", exc_info=True)
    return soft


def uvicorn_options(settings: Any) -> dict[str, Any]:
    """What ``caldec serve`` passes to uvicorn for these limits."""
    GuardedH11Protocol.configure(settings.max_connections, settings.header_timeout_seconds)
    quiet_accept_errors()
    raise_file_limit()
    return {"http": GuardedH11Protocol, "timeout_keep_alive": 5}
