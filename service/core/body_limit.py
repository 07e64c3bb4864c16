"""ASGI middleware that answers 413 to request bodies over a size limit, before any handler,
and 408 to a body that has not fully arrived within a time limit (a slow drip)."""

from __future__ import annotations

import asyncio
import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from caldec.service.core.errors import PayloadTooLarge, RequestTimeout, ServiceError, error_body


class _TooLarge(Exception):
    pass


class _TooSlow(Exception):
    pass


async def _receive_by(receive: Receive, seconds: float) -> Message | None:
    """``receive()``, or ``None`` when it has not answered within ``seconds``. One timer that
    cancels this task if it fires (``asyncio.wait_for`` would cost a task per request)."""
    task = asyncio.current_task()
    assert task is not None
    fired = False

    def expire() -> None:
        nonlocal fired
        fired = True
        task.cancel()

    handle = asyncio.get_running_loop().call_later(max(seconds, 0.0), expire)
    try:
        return await receive()
    except asyncio.CancelledError:
        if not fired:
            raise
        task.uncancel()
        return None
    finally:
        handle.cancel()


class BodySizeLimit:
    """Reject bodies larger than ``max_bytes`` (by Content-Length, or while streaming)."""

    def __init__(self, app: ASGIApp, max_bytes: int, timeout: float | None = None) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout = timeout

    async def _reject(self, send: Send, slow: bool = False) -> None:
        # Rendered here, before any handler exists to catch it, but from the same error classes
        # (type and status) and the same ``{"type", "detail"}`` body as the handler of
        # service.core.errors.
        error: ServiceError = (
            RequestTimeout(f"request body not received within {self.timeout:g} s")
            if slow
            else PayloadTooLarge(f"request body over {self.max_bytes} bytes")
        )
        body = json.dumps(error_body(error.type, error.message)).encode()
        await send(
            {
                "type": "http.response.start",
                "status": error.status_code,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    *([(b"connection", b"close")] if slow else []),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers: dict[bytes, bytes] = dict(scope.get("headers", []))
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_large = int(length) > self.max_bytes
            except ValueError:
                too_large = True
            if too_large:
                await self._reject(send)
                return
        seen = 0
        exceeded = False
        rejected = False
        complete = scope.get("method") in ("GET", "HEAD", "DELETE", "OPTIONS")
        loop = asyncio.get_running_loop()
        deadline = None if self.timeout is None else loop.time() + self.timeout
        slow = False

        async def limited_receive() -> Message:
            nonlocal seen, exceeded, complete, slow
            if complete or deadline is None:
                message = await receive()
            else:  # the whole body must arrive by the deadline, however it trickles in
                arrived = await _receive_by(receive, deadline - loop.time())
                if arrived is None:
                    exceeded = slow = True
                    raise _TooSlow
                message = arrived
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    exceeded = True
                    raise _TooLarge
                complete = not message.get("more_body", False)
            return message

        async def guarded_send(message: Message) -> None:
            # Whatever the app made of the aborted read, the client gets the 413.
            nonlocal rejected
            if not exceeded:
                await send(message)
            elif not rejected:
                rejected = True
                await self._reject(send, slow)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except (_TooLarge, _TooSlow):
            if not rejected:
                await self._reject(send, slow)
