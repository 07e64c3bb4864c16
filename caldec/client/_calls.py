"""The request of every endpoint (README, "Endpoints"), shared by ``Client`` and
``AsyncClient``. Writes are idempotent where the server deduplicates them: a decision or an
order by its event id (the client makes one when none is given), a reward or a sale by event
id and value."""

from __future__ import annotations

from typing import Any
from urllib.parse import quote

from caldec.client._wire import Call, new_event_id, without_none


def _name(value: str) -> str:
    return quote(value, safe="")


# ---------------------------------------------------------------- policies
def create_policy(
    name: str, algorithm: str, arms: list[str], n_features: int, **params: Any
) -> Call:
    body = {"name": name, "algorithm": algorithm, "arms": arms, "n_features": n_features}
    return Call("POST", "/policies", json={**body, **params})


def list_policies(after: int | None, limit: int | None, archived: bool = False) -> Call:
    params = without_none(after=after, limit=limit, archived="true" if archived else None)
    return Call("GET", "/policies", params=params, idempotent=True)


def get_policy(name: str) -> Call:
    return Call("GET", f"/policies/{_name(name)}", idempotent=True)


def versions(name: str, after: int | None, limit: int | None) -> Call:
    params = without_none(after=after, limit=limit)
    return Call("GET", f"/policies/{_name(name)}/versions", params=params, idempotent=True)


def refit(name: str) -> Call:
    # not retried after it may have arrived: with rewards in between, a repeat stores a second
    # refit version
    return Call("POST", f"/policies/{_name(name)}/refit")


def rollback(name: str, version: int) -> Call:
    return Call("POST", f"/policies/{_name(name)}/rollback", json={"version": version})


def archive(name: str, archived: bool) -> Call:
    return Call("POST", f"/policies/{_name(name)}/{'archive' if archived else 'unarchive'}")


def reset(name: str) -> Call:
    return Call("POST", f"/policies/{_name(name)}/reset")


def add_arm(name: str, arm: str) -> Call:
    return Call("POST", f"/policies/{_name(name)}/arms", json={"arm": arm})


def retire_arm(name: str, arm: str) -> Call:
    return Call("DELETE", f"/policies/{_name(name)}/arms/{_name(arm)}")


def stats(name: str, start: str | None, end: str | None, bucket: str) -> Call:
    params = without_none(**{"from": start, "to": end, "bucket": bucket})
    return Call("GET", f"/policies/{_name(name)}/stats", params=params, idempotent=True)


def log(name: str, format: str, start: str | None, end: str | None) -> Call:  # noqa: A002
    params = without_none(**{"format": format, "from": start, "to": end})
    return Call("GET", f"/policies/{_name(name)}/log", params=params, idempotent=True)


def create_evaluation(name: str, body: dict[str, Any]) -> Call:
    return Call("POST", f"/policies/{_name(name)}/evaluations", json=body)


def evaluation(name: str, job_id: int) -> Call:
    return Call("GET", f"/policies/{_name(name)}/evaluations/{int(job_id)}", idempotent=True)


def evaluations(name: str) -> Call:
    return Call("GET", f"/policies/{_name(name)}/evaluations", idempotent=True)


# --------------------------------------------------------------- decisions
def choose_arm(
    policy: str,
    context: Any = None,
    contexts: dict[str, Any] | None = None,
    event_id: str | None = None,
    arms: list[str] | None = None,
    excluded_arms: list[str] | None = None,
) -> Call:
    body = without_none(
        policy=policy, context=context, contexts=contexts, arms=arms, excluded_arms=excluded_arms
    )
    body["event_id"] = event_id or new_event_id()
    return Call("POST", "/choose-arm", json=body, idempotent=True)


def reward(
    event_id: str, value: float, reward_id: str | None = None, policy: str | None = None
) -> Call:
    body = without_none(event_id=event_id, reward=value, reward_id=reward_id, policy=policy)
    return Call("POST", "/webhooks/reward", json=body, idempotent=True, signed=True)


def rewards(events: list[dict[str, Any]], policy: str | None = None) -> Call:
    body = without_none(events=events, policy=policy)
    return Call("POST", "/webhooks/reward", json=body, idempotent=True, signed=True)


def event(
    event_id: str,
    policy: str | None = None,
    store: str | None = None,
    messages_after: int | None = None,
) -> Call:
    params = without_none(policy=policy, store=store, messages_after=messages_after)
    return Call("GET", f"/events/{_name(event_id)}", params=params, idempotent=True)


# --------------------------------------------------------------- inventory
def order(body: dict[str, Any]) -> Call:
    # a repeated order event id is a 409 (not the stored answer): retried only when it cannot
    # have reached the server
    return Call("POST", "/order", json={**body, "event_id": body.get("event_id") or new_event_id()})


def orders(body: dict[str, Any]) -> Call:
    return Call("POST", "/orders", json=body)


def evaluate_orders(body: dict[str, Any]) -> Call:
    return Call("POST", "/orders/evaluate", json=body, idempotent=True)  # logs nothing


def sales(
    event_id: str, demand: float | None, sales: float | None, store: str | None = None
) -> Call:
    body = without_none(event_id=event_id, demand=demand, sales=sales, store=store)
    return Call("POST", "/webhooks/sales", json=body, idempotent=True, signed=True)


def kpis(params: dict[str, Any]) -> Call:
    return Call("GET", "/inventory/kpis", params=params, idempotent=True)


def inventory_refit() -> Call:
    return Call("POST", "/inventory/refit")


# ------------------------------------------------------------------ health
def healthz() -> Call:
    return Call("GET", "/healthz", idempotent=True)


def metrics() -> Call:
    return Call("GET", "/metrics", idempotent=True)
