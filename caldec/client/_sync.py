"""``caldec.client.Client``: the blocking client (httpx)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx

from caldec.client import _calls as calls
from caldec.client._wire import (
    RETRY_STATUSES,
    SIGNATURE_HEADER,
    Call,
    ConnectionFailed,
    Decision,
    RewardAck,
    decision,
    error_of,
    retry_delay,
    reward_ack,
    sign,
)


class Client:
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
        self._secret, self._retries, self._backoff, self._sleep = (
            webhook_secret, retries, backoff, sleep,
        )  # fmt: skip

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # ---------------------------------------------------------------- transport
    def _send(self, call: Call) -> httpx.Response:
        content = None if call.json is None else json.dumps(call.json).encode()
        headers = {"content-type": "application/json"} if content is not None else {}
        attempt = 0
        while True:
            if call.signed and self._secret and content is not None:
                headers[SIGNATURE_HEADER] = sign(self._secret, content)  # fresh per attempt
            try:
                response = self._http.request(
                    call.method, call.path, content=content, params=call.params, headers=headers
                )
            except httpx.TransportError as exc:
                never_sent = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)
                if attempt < self._retries and (call.idempotent or never_sent):
                    attempt += 1
                    self._sleep(retry_delay(attempt, self._backoff, None))
                    continue
                raise ConnectionFailed(
                    str(self._http.base_url), str(exc) or type(exc).__name__
                ) from exc
            if (
                response.status_code in RETRY_STATUSES
                and call.idempotent
                and attempt < self._retries
            ):
                attempt += 1
                self._sleep(
                    retry_delay(attempt, self._backoff, response.headers.get("Retry-After"))
                )
                continue
            if response.status_code >= 400:
                raise error_of(response)
            return response

    def _json(self, call: Call) -> Any:
        return self._send(call).json()

    # ---------------------------------------------------------------- policies
    def create_policy(
        self, name: str, algorithm: str, arms: list[str], n_features: int, **params: Any
    ) -> dict[str, Any]:
        """Create a policy (``linucb`` or ``callinucb``) with any policy parameter."""
        out: dict[str, Any] = self._json(
            calls.create_policy(name, algorithm, arms, n_features, **params)
        )
        return out

    def list_policies(self, archived: bool = False) -> Iterator[dict[str, Any]]:
        """Every policy, following the server's pages."""
        after: int | None = None
        while True:
            response = self._send(calls.list_policies(after, None, archived))
            yield from response.json()
            cursor = response.headers.get("X-Next-Cursor")
            if cursor is None:
                return
            after = int(cursor)

    def get_policy(self, name: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.get_policy(name))
        return out

    def versions(self, name: str) -> list[dict[str, Any]]:
        """Every stored model version of the policy, oldest first."""
        out: list[dict[str, Any]] = []
        after: int | None = None
        while True:
            response = self._send(calls.versions(name, after, None))
            out += response.json()
            cursor = response.headers.get("X-Next-Cursor")
            if cursor is None:
                return out
            after = int(cursor)

    def refit(self, name: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.refit(name))
        return out

    def rollback(self, name: str, version: int) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.rollback(name, version))
        return out

    def archive(self, name: str) -> dict[str, Any]:
        """Stop serving decisions (the log, the model and later rewards stay)."""
        out: dict[str, Any] = self._json(calls.archive(name, True))
        return out

    def unarchive(self, name: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.archive(name, False))
        return out

    def reset(self, name: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.reset(name))
        return out

    def add_arm(self, name: str, arm: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.add_arm(name, arm))
        return out

    def retire_arm(self, name: str, arm: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.retire_arm(name, arm))
        return out

    def stats(
        self, name: str, start: str | None = None, end: str | None = None, bucket: str = "hour"
    ) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.stats(name, start, end, bucket))
        return out

    def log(
        self,
        name: str,
        format: str = "dsjson",
        start: str | None = None,
        end: str | None = None,  # noqa: A002
    ) -> Iterator[dict[str, Any]]:
        """The policy's rewarded rounds, one dict per line, streamed."""
        call = calls.log(name, format, start, end)
        try:
            with self._http.stream(call.method, call.path, params=call.params) as response:
                if response.status_code >= 400:
                    response.read()
                    raise error_of(response)
                for line in response.iter_lines():
                    if line.strip():
                        yield json.loads(line)
        except httpx.TransportError as exc:  # streamed: not retried, but still typed
            raise ConnectionFailed(
                str(self._http.base_url), str(exc) or type(exc).__name__
            ) from exc

    def create_evaluation(self, name: str, **body: Any) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.create_evaluation(name, body))
        return out

    def evaluation(self, name: str, job_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.evaluation(name, job_id))
        return out

    def evaluations(self, name: str) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self._json(calls.evaluations(name))
        return out

    # --------------------------------------------------------------- decisions
    def choose_arm(
        self,
        policy: str,
        context: Any = None,
        *,
        contexts: dict[str, Any] | None = None,
        event_id: str | None = None,
        arms: list[str] | None = None,
        excluded_arms: list[str] | None = None,
    ) -> Decision:
        """Choose an arm; retried safely (the event id, made here when not given, makes a
        retry return the stored decision)."""
        call = calls.choose_arm(policy, context, contexts, event_id, arms, excluded_arms)
        response = self._send(call)
        return decision(response.json(), response.headers.get("X-Caldec-Replayed") == "true")

    def reward(
        self,
        event_id: str,
        reward: float,
        reward_id: str | None = None,
        policy: str | None = None,
    ) -> RewardAck:
        """One reward; name the ``policy`` when the id may be used by several of the
        policies the key can use (event ids are unique per policy)."""
        call = calls.reward(event_id, reward, reward_id, policy)
        return reward_ack(self._json(call))

    def rewards(self, events: list[dict[str, Any]], policy: str | None = None) -> RewardAck:
        """A batch of ``{"event_id", "reward", "reward_id"?, "policy"?}``: all or nothing
        (``policy``: of every event that names none)."""
        return reward_ack(self._json(calls.rewards(events, policy)))

    def event(
        self,
        event_id: str,
        policy: str | None = None,
        store: str | None = None,
        messages_after: int | None = None,
    ) -> dict[str, Any]:
        """A logged event; ``policy`` or ``store`` names it where its id is used by several
        (a 409 says so); ``messages_after`` pages its reward messages."""
        call = calls.event(event_id, policy, store, messages_after)
        out: dict[str, Any] = self._json(call)
        return out

    # --------------------------------------------------------------- inventory
    def order(self, **body: Any) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.order(body))
        return out

    def orders(self, **body: Any) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.orders(body))
        return out

    def evaluate_orders(self, **body: Any) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.evaluate_orders(body))
        return out

    def sales(
        self,
        event_id: str,
        *,
        demand: float | None = None,
        sales: float | None = None,
        store: str | None = None,
    ) -> dict[str, Any]:
        """An order's outcome; ``store`` names the order where its id is used in several
        stores (order event ids are unique per store)."""
        out: dict[str, Any] = self._json(calls.sales(event_id, demand, sales, store))
        return out

    def kpis(self, **params: Any) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self._json(calls.kpis(params))
        return out

    def inventory_refit(self) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.inventory_refit())
        return out

    # ------------------------------------------------------------------ health
    def healthz(self) -> dict[str, Any]:
        out: dict[str, Any] = self._json(calls.healthz())
        return out

    def metrics(self) -> str:
        return self._send(calls.metrics()).text
