"""``caldec.client.AsyncClient``: the asyncio client (httpx), the same methods as ``Client``
awaited."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import httpx

from caldec.client._endpoints import JSON, Awaiting, Endpoints, Send, Steps, T, connection_failed
from caldec.client._wire import error_of


class AsyncClient(Endpoints, Awaiting):
    """Every caldec endpoint as a coroutine method, with ``Client``'s options (``sleep`` a
    coroutine function here).

    >>> async with AsyncClient("http://127.0.0.1:8000") as caldec:  # doctest: +SKIP
    ...     d = await caldec.choose_arm("banner", context=[0.1] * 8)
    ...     await caldec.reward(d.event_id, 1.0)
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        *,
        api_key: str | None = None,
        webhook_secret: str | None = None,
        timeout: float = 10.0,
        retries: int = 3,
        backoff: float = 0.2,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.AsyncClient(
            base_url=base_url, headers=headers, timeout=timeout, transport=transport
        )
        self._options(self._http.base_url, webhook_secret, retries, backoff)
        self._sleep = sleep

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _drive(self, steps: Steps[T]) -> T:
        """Runs an endpoint's steps, awaiting each request and each retry's wait."""
        outcome: httpx.Response | httpx.TransportError | None = None
        while True:
            try:
                step = steps.send(outcome)
            except StopIteration as done:
                return done.value  # type: ignore[no-any-return]
            if isinstance(step, Send):
                try:
                    outcome = await self._http.request(*step.args, **step.kwargs)
                except httpx.TransportError as exc:
                    outcome = exc
            else:
                await self._sleep(step)
                outcome = None

    async def list_policies(self, archived: bool = False) -> AsyncIterator[JSON]:
        """Every policy, following the server's pages."""
        after: int | None = None
        while True:
            page, after = await self._policy_page(after, archived)
            for policy in page:
                yield policy
            if after is None:
                return

    async def log(
        self,
        name: str,
        format: str = "dsjson",
        start: str | None = None,
        end: str | None = None,  # noqa: A002
    ) -> AsyncIterator[dict[str, Any]]:
        """The policy's rewarded rounds, one dict per line, streamed."""
        call = self._log_call(name, format, start, end)
        try:
            async with self._http.stream(call.method, call.path, params=call.params) as response:
                if response.status_code >= 400:
                    await response.aread()
                    raise error_of(response)
                async for line in response.aiter_lines():
                    if line.strip():
                        yield json.loads(line)
        except httpx.TransportError as exc:  # streamed: not retried, but still typed
            raise connection_failed(self._base_url, exc) from exc
