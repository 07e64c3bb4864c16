"""Every endpoint written once, for ``Client`` and ``AsyncClient`` both.

An endpoint is a generator: it yields what it needs done (a ``Send``, or seconds to sleep
before a retry), is sent back what came of it (an httpx response, or the transport error), and
returns its answer. ``Client`` drives it blocking, ``AsyncClient`` awaiting; neither restates an
endpoint. Writes are idempotent where the server deduplicates them: a decision or an order by
its event id (made here when none is given), a reward or a sale by event id and value."""

from __future__ import annotations

import json
from typing import Any
from urllib.parse import quote

import httpx

from caldec.client._steps import JSON, Awaiting, Blocking, Send, Steps, T, endpoint
from caldec.client._wire import (
    RETRY_STATUSES,
    SIGNATURE_HEADER,
    Call,
    ConnectionFailed,
    Decision,
    RewardAck,
    decision,
    error_of,
    new_event_id,
    retry_delay,
    reward_ack,
    sign,
    without_none,
)

__all__ = ["JSON", "Awaiting", "Blocking", "Endpoints", "Send", "Steps", "T", "connection_failed"]


def _name(value: str) -> str:
    return quote(value, safe="")


def connection_failed(base_url: object, exc: httpx.TransportError) -> ConnectionFailed:
    return ConnectionFailed(str(base_url), str(exc) or type(exc).__name__)


class Endpoints:
    """What both clients share: the options, the retry rule and every endpoint."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for name, value in vars(Endpoints).items():
            if isinstance(value, endpoint):
                setattr(cls, name, value.method(cls, name))

    def _options(
        self, base_url: object, webhook_secret: str | None, retries: int, backoff: float
    ) -> None:
        self._base_url = str(base_url)
        self._secret, self._retries, self._backoff = webhook_secret, retries, backoff

    # ---------------------------------------------------------------- transport
    def _exchange(self, call: Call) -> Steps[httpx.Response]:
        """Sends ``call``, again after no answer or a 408/429/502/503/504 while it may be
        retried (a call that is not idempotent only when the connection was never made)."""
        content = None if call.json is None else json.dumps(call.json).encode()
        headers = {"content-type": "application/json"} if content is not None else {}
        attempt = 0
        while True:
            if call.signed and self._secret and content is not None:
                headers[SIGNATURE_HEADER] = sign(self._secret, content)  # fresh per attempt
            outcome = yield Send(call.method, call.path, content, call.params, dict(headers))
            if isinstance(outcome, httpx.TransportError):
                never_sent = isinstance(outcome, httpx.ConnectError | httpx.ConnectTimeout)
                if attempt < self._retries and (call.idempotent or never_sent):
                    attempt += 1
                    yield retry_delay(attempt, self._backoff, None)
                    continue
                raise connection_failed(self._base_url, outcome) from outcome
            assert outcome is not None
            retry = outcome.status_code in RETRY_STATUSES and call.idempotent
            if retry and attempt < self._retries:
                attempt += 1
                yield retry_delay(attempt, self._backoff, outcome.headers.get("Retry-After"))
                continue
            if outcome.status_code >= 400:
                raise error_of(outcome)
            return outcome

    def _json(self, call: Call) -> Steps[JSON]:
        out: JSON = (yield from self._exchange(call)).json()
        return out

    def _json_list(self, call: Call) -> Steps[list[JSON]]:
        out: list[JSON] = (yield from self._exchange(call)).json()
        return out

    def _page(
        self, path: str, params: dict[str, Any], after: int | None
    ) -> Steps[tuple[list[JSON], int | None]]:
        """One page of a listing and the cursor of the next (None: this was the last)."""
        params = without_none(after=after, **params)
        response = yield from self._exchange(Call("GET", path, params=params, idempotent=True))
        cursor = response.headers.get("X-Next-Cursor")
        page: list[JSON] = response.json()
        return page, None if cursor is None else int(cursor)

    def _pages(self, path: str, params: dict[str, Any]) -> Steps[list[JSON]]:
        out, after = yield from self._page(path, params, None)
        while after is not None:
            page, after = yield from self._page(path, params, after)
            out += page
        return out

    # ---------------------------------------------------------------- policies
    @endpoint
    def create_policy(
        self, /, name: str, algorithm: str, arms: list[str], n_features: int, **params: Any
    ) -> Steps[JSON]:
        """Create a policy (``linucb`` or ``callinucb``) with any policy parameter (a hybrid
        one: ``model="hybrid", arm_features={arm: [numbers]}``)."""
        body = {"name": name, "algorithm": algorithm, "arms": arms, "n_features": n_features}
        return (yield from self._json(Call("POST", "/policies", json={**body, **params})))

    @endpoint
    def _policy_page(
        self, after: int | None, archived: bool
    ) -> Steps[tuple[list[JSON], int | None]]:
        return (
            yield from self._page("/policies", {"archived": "true" if archived else None}, after)
        )

    @endpoint
    def get_policy(self, name: str) -> Steps[JSON]:
        return (yield from self._json(Call("GET", f"/policies/{_name(name)}", idempotent=True)))

    @endpoint
    def versions(self, name: str) -> Steps[list[JSON]]:
        """Every stored model version of the policy, oldest first."""
        return (yield from self._pages(f"/policies/{_name(name)}/versions", {}))

    @endpoint
    def refit(self, name: str) -> Steps[JSON]:
        # not retried after it may have arrived: with rewards in between, a repeat stores a
        # second refit version
        return (yield from self._json(Call("POST", f"/policies/{_name(name)}/refit")))

    @endpoint
    def refits(self, name: str) -> Steps[list[JSON]]:
        """Every stored refit attempt of the policy, accepted or rejected, the newest first."""
        return (yield from self._pages(f"/policies/{_name(name)}/refits", {}))

    @endpoint
    def rollback(self, name: str, version: int) -> Steps[JSON]:
        path = f"/policies/{_name(name)}/rollback"
        return (yield from self._json(Call("POST", path, json={"version": version})))

    @endpoint
    def archive(self, name: str) -> Steps[JSON]:
        """Stop serving decisions (the log, the model and later rewards stay)."""
        return (yield from self._json(Call("POST", f"/policies/{_name(name)}/archive")))

    @endpoint
    def unarchive(self, name: str) -> Steps[JSON]:
        return (yield from self._json(Call("POST", f"/policies/{_name(name)}/unarchive")))

    @endpoint
    def reset(self, name: str) -> Steps[JSON]:
        return (yield from self._json(Call("POST", f"/policies/{_name(name)}/reset")))

    @endpoint
    def add_arm(self, name: str, arm: str, features: list[float] | None = None) -> Steps[JSON]:
        """Add an arm (a hybrid policy's with its ``features``), or bring back a retired one."""
        path = f"/policies/{_name(name)}/arms"
        return (
            yield from self._json(Call("POST", path, json=without_none(arm=arm, features=features)))
        )

    @endpoint
    def describe_arm(self, name: str, arm: str, features: list[float]) -> Steps[JSON]:
        """Describe a hybrid policy's arm by new features (its rewards are re-read through them)."""
        path = f"/policies/{_name(name)}/arms/{_name(arm)}/features"
        return (yield from self._json(Call("PUT", path, json={"features": features})))

    @endpoint
    def retire_arm(self, name: str, arm: str) -> Steps[JSON]:
        path = f"/policies/{_name(name)}/arms/{_name(arm)}"
        return (yield from self._json(Call("DELETE", path)))

    @endpoint
    def stats(
        self, name: str, start: str | None = None, end: str | None = None, bucket: str = "hour"
    ) -> Steps[JSON]:
        params = without_none(**{"from": start, "to": end, "bucket": bucket})
        call = Call("GET", f"/policies/{_name(name)}/stats", params=params, idempotent=True)
        return (yield from self._json(call))

    @endpoint
    def create_evaluation(self, /, name: str, **body: Any) -> Steps[JSON]:
        path = f"/policies/{_name(name)}/evaluations"
        return (yield from self._json(Call("POST", path, json=body)))

    @endpoint
    def evaluation(self, name: str, job_id: int) -> Steps[JSON]:
        path = f"/policies/{_name(name)}/evaluations/{int(job_id)}"
        return (yield from self._json(Call("GET", path, idempotent=True)))

    @endpoint
    def cancel_evaluation(self, name: str, job_id: int) -> Steps[JSON]:
        """Cancel a queued or running evaluation (409 once it finished)."""
        path = f"/policies/{_name(name)}/evaluations/{int(job_id)}"
        return (yield from self._json(Call("DELETE", path)))

    @endpoint
    def pending(self, name: str) -> Steps[JSON]:
        """The policy's open reward windows."""
        path = f"/policies/{_name(name)}/pending"
        return (yield from self._json(Call("GET", path, idempotent=True)))

    @endpoint
    def evaluations(self, name: str) -> Steps[list[JSON]]:
        path = f"/policies/{_name(name)}/evaluations"
        return (yield from self._json_list(Call("GET", path, idempotent=True)))

    @staticmethod
    def _log_call(name: str, format: str, start: str | None, end: str | None) -> Call:  # noqa: A002
        params = without_none(**{"format": format, "from": start, "to": end})
        return Call("GET", f"/policies/{_name(name)}/log", params=params, idempotent=True)

    # --------------------------------------------------------------- decisions
    @endpoint
    def choose_arm(
        self,
        policy: str,
        context: Any = None,
        *,
        contexts: dict[str, Any] | None = None,
        event_id: str | None = None,
        arms: list[str] | None = None,
        excluded_arms: list[str] | None = None,
    ) -> Steps[Decision]:
        """Choose an arm; retried safely (the event id, made here when not given, makes a
        retry return the stored decision)."""
        body = without_none(
            policy=policy,
            context=context,
            contexts=contexts,
            arms=arms,
            excluded_arms=excluded_arms,
            event_id=event_id or new_event_id(),
        )
        response = yield from self._exchange(
            Call("POST", "/choose-arm", json=body, idempotent=True)
        )
        return decision(response.json(), response.headers.get("X-Caldec-Replayed") == "true")

    @endpoint
    def reward(
        self,
        event_id: str,
        reward: float,
        reward_id: str | None = None,
        policy: str | None = None,
    ) -> Steps[RewardAck]:
        """One reward; name the ``policy`` when the id may be used by several of the
        policies the key can use (event ids are unique per policy)."""
        body = without_none(event_id=event_id, reward=reward, reward_id=reward_id, policy=policy)
        return reward_ack((yield from self._json(_webhook("/webhooks/reward", body))))

    @endpoint
    def rewards(self, events: list[dict[str, Any]], policy: str | None = None) -> Steps[RewardAck]:
        """A batch of ``{"event_id", "reward", "reward_id"?, "policy"?}``: all or nothing
        (``policy``: of every event that names none)."""
        body = without_none(events=events, policy=policy)
        return reward_ack((yield from self._json(_webhook("/webhooks/reward", body))))

    @endpoint
    def event(
        self,
        event_id: str,
        policy: str | None = None,
        store: str | None = None,
        messages_after: int | None = None,
    ) -> Steps[JSON]:
        """A logged event; ``policy`` or ``store`` names it where its id is used by several
        (a 409 says so); ``messages_after`` pages its reward messages."""
        params = without_none(policy=policy, store=store, messages_after=messages_after)
        call = Call("GET", f"/events/{_name(event_id)}", params=params, idempotent=True)
        return (yield from self._json(call))

    # --------------------------------------------------------------- inventory
    @endpoint
    def order(
        self,
        /,
        item: str,
        inventory: list[float],
        date: str,
        *,
        store: str | None = None,
        planner: str | None = None,
        event_id: str | None = None,
        **state: Any,
    ) -> Steps[JSON]:
        """One item's order for ``date`` (ISO) from its shelf ``inventory`` (units by days
        left); ``state`` takes the rest of ``POST /order``'s body (``pipeline``, ``history``,
        ``parameters``, ``promotion``, ``price``, ...). Retried only when it cannot have
        reached the server (a repeated order event id is a 409, not the stored answer)."""
        body = without_none(
            item=item, inventory=inventory, date=date, store=store, planner=planner,
            event_id=event_id or new_event_id(), **state,
        )  # fmt: skip
        return (yield from self._json(Call("POST", "/order", json=body)))

    @endpoint
    def orders(
        self,
        /,
        date: str,
        items: list[dict[str, Any]],
        *,
        store: str | None = None,
        planner: str | None = None,
        event_id: str | None = None,
        parameters: dict[str, Any] | None = None,
    ) -> Steps[JSON]:
        """Every item of one store-day (``items``: each ``POST /order``'s item fields), one
        answer per item."""
        body = without_none(
            date=date, items=items, store=store, planner=planner, event_id=event_id,
            parameters=parameters,
        )  # fmt: skip
        return (yield from self._json(Call("POST", "/orders", json=body)))

    @endpoint
    def evaluate_orders(
        self,
        /,
        date: str,
        items: list[dict[str, Any]],
        *,
        store: str | None = None,
        planner: str | None = None,
        parameters: dict[str, Any] | None = None,
    ) -> Steps[JSON]:
        """What each item's order (or its ``quantity``) is expected to do; logs nothing."""
        body = without_none(
            date=date, items=items, store=store, planner=planner, parameters=parameters
        )
        call = Call("POST", "/orders/evaluate", json=body, idempotent=True)  # logs nothing
        return (yield from self._json(call))

    @endpoint
    def sales(
        self,
        event_id: str,
        *,
        demand: float | None = None,
        sales: float | None = None,
        store: str | None = None,
    ) -> Steps[JSON]:
        """An order's outcome; ``store`` names the order where its id is used in several
        stores (order event ids are unique per store)."""
        body = without_none(event_id=event_id, demand=demand, sales=sales, store=store)
        return (yield from self._json(_webhook("/webhooks/sales", body)))

    @endpoint
    def kpis(self, /, **params: Any) -> Steps[list[JSON]]:
        call = Call("GET", "/inventory/kpis", params=params, idempotent=True)
        return (yield from self._json_list(call))

    @endpoint
    def inventory_refit(self) -> Steps[JSON]:
        return (yield from self._json(Call("POST", "/inventory/refit")))

    # ------------------------------------------------------------------ health
    @endpoint
    def healthz(self) -> Steps[JSON]:
        return (yield from self._json(Call("GET", "/healthz", idempotent=True)))

    @endpoint
    def livez(self) -> Steps[JSON]:
        return (yield from self._json(Call("GET", "/livez", idempotent=True)))

    @endpoint
    def metrics(self) -> Steps[str]:
        return (yield from self._exchange(Call("GET", "/metrics", idempotent=True))).text


def _webhook(path: str, body: dict[str, Any]) -> Call:
    return Call("POST", path, json=body, idempotent=True, signed=True)
