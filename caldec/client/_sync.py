"""``caldec.client.Client``: the blocking client (httpx)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx

from caldec.client._endpoints import JSON, Blocking, Endpoints, Send, Steps, T, connection_failed
from caldec.client._wire import error_of


class Client(Endpoints, Blocking):
    """Every caldec endpoint as a method.

    ``api_key``: sent as ``Authorization: Bearer`` (keys mode). ``webhook_secret``: signs the
    reward and sales webhooks (``CALDEC_WEBHOOK_SECRET`` on the server). ``retries``: how many
    times an idempotent call is sent again after no answer or a 408/429/502/503/504 (waiting
    ``backoff * 2^n`` seconds, or the server's ``Retry-After``); a call that is not idempotent
    is retried only when the connection was never made. ``sleep`` is injectable for tests.

    >>> with Client("http://127.0.0.1:8000") as caldec:  # doctest: +SKIP
    ...     d = caldec.choose_arm("banner", context=[0.1] * 8)
    ...     caldec.reward(d.event_id, 1.0)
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
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url, headers=headers, timeout=timeout, transport=transport
        )
        self._options(self._http.base_url, webhook_secret, retries, backoff)
        self._sleep = sleep

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _drive(self, steps: Steps[T]) -> T:
        """Runs an endpoint's steps: sends each request, sleeps each retry's wait."""
        outcome: httpx.Response | httpx.TransportError | None = None
        while True:
            try:
                step = steps.send(outcome)
            except StopIteration as done:
                return done.value  # type: ignore[no-any-return]
            if isinstance(step, Send):
                try:
                    outcome = self._http.request(*step.args, **step.kwargs)
                except httpx.TransportError as exc:
                    outcome = exc
            else:
                self._sleep(step)
                outcome = None

    def list_policies(self, archived: bool = False) -> Iterator[JSON]:
        """Every policy, following the server's pages."""
        page, after = self._policy_page(None, archived)
        yield from page
        while after is not None:
            page, after = self._policy_page(after, archived)
            yield from page

    def log(
        self,
        name: str,
        format: str = "dsjson",
        start: str | None = None,
        end: str | None = None,  # noqa: A002
    ) -> Iterator[dict[str, Any]]:
        """The policy's rewarded rounds, one dict per line, streamed."""
        call = self._log_call(name, format, start, end)
        try:
            with self._http.stream(call.method, call.path, params=call.params) as response:
                if response.status_code >= 400:
                    response.read()
                    raise error_of(response)
                for line in response.iter_lines():
                    if line.strip():
                        yield json.loads(line)
        except httpx.TransportError as exc:  # streamed: not retried, but still typed
            raise connection_failed(self._base_url, exc) from exc
