"""Tenants that cannot touch each other (issue 26), against a real ``caldec serve`` in keys mode
on SQLite and PostgreSQL: event ids are per policy, so a key limited to one policy can neither
see, squat nor write another policy's events; retries, reward batches and reward parts answer
per event, never 500; every refusal is a ``{"type", "detail"}`` 4xx that changes no row.

The module's server log is checked for unhandled errors (500s) when the module ends."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest

from caldec.service.auth.keys import create_key
from caldec.service.bandits.tables import RewardMessageRow
from caldec.service.core.db import make_engine, make_session_factory
from caldec.service.core.signatures import HEADER, sign
from caldec.service.migrate import upgrade
from tests.service.bandits.test_api import row_counts
from tests.service.conftest import count_rows
from tests.service.live_server import DATABASES, ENV, SECRET, Live, _database, assert_4xx
from tests.service.test_durability import _free_port, start_server

MAX_PARTS = 5
KEYS_ENV = {**ENV, "CALDEC_AUTH": "keys", "CALDEC_MAX_REWARD_PARTS": str(MAX_PARTS)}


class KeysLive(Live):
    def start(self) -> None:
        env = {**KEYS_ENV, "CALDEC_DATABASE_URL": self.url, "CALDEC_PORT": str(self.port)}
        self.proc = start_server(env, self.port, self.log, wait=90)


@dataclass
class Caller:
    """One API key's view of the live server."""

    live: Live
    key: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}

    def post(self, path: str, body: Any) -> httpx.Response:
        return self.live.post(path, body, headers=self.headers)

    def get(self, path: str) -> httpx.Response:
        return self.live.get(path, headers=self.headers)

    def delete(self, path: str) -> httpx.Response:
        return httpx.delete(f"{self.live.base}{path}", headers=self.headers, timeout=30)

    def put(self, path: str, body: Any) -> httpx.Response:
        return httpx.put(f"{self.live.base}{path}", json=body, headers=self.headers, timeout=30)

    def choose(self, policy: str, event_id: str | None = None, **kw: Any) -> httpx.Response:
        body: dict[str, Any] = {"policy": policy, "context": [0.5, 0.25], **kw}
        if event_id is not None:
            body["event_id"] = event_id
        return self.post("/choose-arm", body)

    def reward(self, body: Any) -> httpx.Response:
        raw = json.dumps(body).encode()
        headers = {**self.headers, HEADER: sign(SECRET, raw)}
        return self.live.raw_post("/webhooks/reward", raw, headers)


@dataclass
class Tenants:
    live: Live
    admin: Caller  # every policy
    alpha: Caller  # limited to policies alpha, alpha-sum and alpha-first
    beta: Caller  # limited to policy beta
    shop: Caller  # inventory of store s7 only: no policy


@pytest.fixture(scope="module", params=DATABASES)
def tenants(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Tenants]:
    tmp = tmp_path_factory.mktemp(f"tenants-{request.param}")
    with _database(request, tmp) as url:
        upgrade(url)
        engine = make_engine(url)
        factory = make_session_factory(engine)
        scopes = ["admin", "decide", "feedback"]
        admin, _ = create_key(factory, "ops", scopes, None)
        alpha, _ = create_key(factory, "alpha-team", scopes, ["alpha", "alpha-sum", "alpha-first"])
        beta, _ = create_key(factory, "beta-team", scopes, ["beta"])
        shop, _ = create_key(factory, "shop-7", scopes, None, stores=["s7"])
        engine.dispose()
        port = _free_port()
        live = KeysLive(url, f"http://127.0.0.1:{port}", port, tmp / "server.log")
        live.start()
        try:
            callers = [Caller(live, key) for key in (admin, alpha, beta, shop)]
            world = Tenants(live, *callers)
            base = {"algorithm": "linucb", "arms": ["a", "b", "c"], "n_features": 2}
            for name in ("alpha", "beta"):
                assert world.admin.post("/policies", {"name": name, **base}).status_code == 201
            windowed = {**base, "reward_window_seconds": 3600}
            for name, combine in (("alpha-sum", "sum"), ("alpha-first", "earliest")):
                body = {"name": name, **windowed, "multiple_rewards": combine}
                response = world.admin.post("/policies", body)
                assert response.status_code == 201, response.text
            yield world
        finally:
            live.stop()
        log = live.log_text()
        assert "unhandled error" not in log and " 500 " not in log, log[-3000:]


def _same_refusal(a: httpx.Response, b: httpx.Response, a_id: str, b_id: str) -> None:
    """Two answers a caller cannot tell apart (but for the id each names)."""
    assert a.status_code == b.status_code, (a.text, b.text)
    assert a.json() == json.loads(b.text.replace(b_id, a_id)), (a.text, b.text)


def test_a_key_cannot_tell_another_policys_event_ids_from_unused_ones(tenants: Tenants) -> None:
    assert tenants.beta.choose("beta", "beta-secret-1").status_code == 200
    before = row_counts(tenants.live.url)
    # reading: the other policy's id and an unused id get the same 404
    used, unused = tenants.alpha.get("/events/beta-secret-1"), tenants.alpha.get("/events/no-1")
    assert_4xx(used, 404)
    _same_refusal(used, unused, "beta-secret-1", "no-1")
    # rewarding: the same 404
    used = tenants.alpha.reward({"event_id": "beta-secret-1", "reward": 1.0})
    unused = tenants.alpha.reward({"event_id": "no-1", "reward": 1.0})
    assert_4xx(used, 404)
    _same_refusal(used, unused, "beta-secret-1", "no-1")
    # naming the other policy changes nothing
    named = tenants.alpha.reward({"event_id": "beta-secret-1", "policy": "beta", "reward": 1.0})
    _same_refusal(named, unused, "beta-secret-1", "no-1")
    assert row_counts(tenants.live.url) == before
    # deciding: the id is free in alpha, as an unused one is (no 409 that says it exists)
    assert tenants.alpha.choose("alpha", "beta-secret-1").status_code == 200
    assert tenants.alpha.choose("alpha", "no-1").status_code == 200


def test_a_key_cannot_describe_or_add_another_policys_arms(tenants: Tenants) -> None:
    """The arm routes answer another policy as an unused name: the same 403, nothing written."""
    before = row_counts(tenants.live.url)
    for path, body in (("/arms/a/features", {"features": [1.0]}), ("/arms", {"arm": "z"})):
        call = tenants.alpha.put if path.endswith("features") else tenants.alpha.post
        used, unused = call(f"/policies/beta{path}", body), call(f"/policies/nobody{path}", body)
        assert_4xx(used, 403)
        _same_refusal(used, unused, "beta", "nobody")
    assert row_counts(tenants.live.url) == before


def test_an_id_taken_first_by_another_policy_still_serves_its_owner(tenants: Tenants) -> None:
    squat = tenants.alpha.choose("alpha", "order-1001")
    assert squat.status_code == 200
    own = tenants.beta.choose("beta", "order-1001")
    assert own.status_code == 200, own.text
    # beta's reward pipeline names no policy: it is beta's event for beta's key
    response = tenants.beta.reward({"event_id": "order-1001", "reward": 2.5})
    assert response.status_code == 200, response.text
    assert response.json()["results"][0]["policy"] == "beta"
    mine = tenants.beta.get("/events/order-1001").json()
    assert mine["policy"] == "beta" and mine["reward"]["reward"] == 2.5
    theirs = tenants.alpha.get("/events/order-1001").json()
    assert theirs["policy"] == "alpha" and theirs["reward"] is None
    assert theirs["arm"] == squat.json()["arm"]


def test_an_id_used_by_two_readable_policies_must_be_named(tenants: Tenants) -> None:
    for caller, policy in ((tenants.alpha, "alpha"), (tenants.beta, "beta")):
        assert caller.choose(policy, "shared-7").status_code == 200
    before = row_counts(tenants.live.url)
    ambiguous = tenants.admin.reward({"event_id": "shared-7", "reward": 1.0})
    assert_4xx(ambiguous, 409)
    assert "policy" in ambiguous.json()["detail"]
    assert_4xx(tenants.admin.get("/events/shared-7"), 409)
    batch = {"events": [{"event_id": "shared-7", "reward": 1.0, "policy": "alpha"}]}
    assert row_counts(tenants.live.url) == before
    named = tenants.admin.reward(batch)
    assert named.status_code == 200 and named.json()["results"][0]["policy"] == "alpha"
    assert tenants.admin.get("/events/shared-7?policy=alpha").json()["reward"]["reward"] == 1.0
    assert tenants.admin.get("/events/shared-7?policy=beta").json()["reward"] is None
    # the body's policy applies to every event that names none
    top = tenants.admin.reward(
        {"policy": "beta", "events": [{"event_id": "shared-7", "reward": 3.0}]}
    )
    assert top.status_code == 200 and top.json()["results"][0]["policy"] == "beta"


def test_one_event_twice_in_a_batch_under_two_reward_ids_answers_per_event(
    tenants: Tenants,
) -> None:
    caller = tenants.alpha
    for policy in ("alpha", "alpha-first"):
        event = f"twice-{policy}"
        assert caller.choose(policy, event).status_code == 200
        before = row_counts(tenants.live.url)
        changed = {
            "events": [
                {"event_id": event, "reward": 5.0, "reward_id": "x"},
                {"event_id": event, "reward": 6.0, "reward_id": "y"},
            ]
        }
        assert_4xx(caller.reward(changed), 409)
        assert row_counts(tenants.live.url) == before
        same = {
            "events": [
                {"event_id": event, "reward": 5.0, "reward_id": "x"},
                {"event_id": event, "reward": 5.0, "reward_id": "y"},
            ]
        }
        response = caller.reward(same)
        assert response.status_code == 200, response.text
        # the second is a duplicate of the first (inside a window too: not 'late')
        assert [r["status"] for r in response.json()["results"]] == ["recorded", "duplicate"]


def test_a_retried_decision_is_answered_after_arms_versions_and_archive_change(
    tenants: Tenants,
) -> None:
    admin = tenants.admin
    base = {"algorithm": "linucb", "arms": ["a", "b", "c"], "n_features": 2}
    assert admin.post("/policies", {"name": "retry", **base}).status_code == 201
    first = admin.choose("retry", "retry-1", excluded_arms=["c"])
    assert first.status_code == 200
    answer = first.json()

    def again() -> httpx.Response:
        response = admin.choose("retry", "retry-1", excluded_arms=["c"])
        assert response.status_code == 200, response.text
        assert response.headers.get("x-caldec-replayed") == "true"
        assert response.json() == answer
        return response

    assert admin.post("/policies/retry/arms", {"arm": "d"}).status_code == 201
    again()
    other = "b" if answer["arm"] == "a" else "a"
    assert admin.delete(f"/policies/retry/arms/{other}").status_code == 200
    again()
    assert admin.reward({"event_id": "retry-1", "reward": 1.0}).status_code == 200
    assert admin.post("/policies/retry/rollback", {"version": 1}).status_code == 200
    again()
    assert admin.post("/policies/retry/archive", {}).status_code == 200
    before = row_counts(tenants.live.url)
    again()
    assert row_counts(tenants.live.url) == before
    # a different request under the same id is still refused, as a new one is while archived
    assert_4xx(admin.choose("retry", "retry-1"), 409)
    assert_4xx(admin.choose("retry", "retry-2"), 409)
    assert admin.post("/policies/retry/unarchive", {}).status_code == 200


def _messages(url: str) -> int:
    return count_rows(url, RewardMessageRow)


def test_reward_parts_per_event_are_bounded_and_the_event_pages_them(tenants: Tenants) -> None:
    caller = tenants.alpha
    assert caller.choose("alpha-sum", "parts-1").status_code == 200
    parts = [{"event_id": "parts-1", "reward": 1.0, "reward_id": f"p{i}"} for i in range(MAX_PARTS)]
    response = caller.reward({"events": parts})
    assert response.status_code == 200, response.text
    assert {r["status"] for r in response.json()["results"]} == {"pending"}
    before, held = row_counts(tenants.live.url), _messages(tenants.live.url)
    extra = caller.reward({"event_id": "parts-1", "reward": 1.0, "reward_id": "one-more"})
    assert_4xx(extra, 409)
    assert extra.json()["type"] == "quota_exceeded"
    assert row_counts(tenants.live.url) == before and _messages(tenants.live.url) == held
    # a retry of a kept part is still a duplicate, not a refusal
    again = caller.reward({"event_id": "parts-1", "reward": 1.0, "reward_id": "p0"})
    assert again.status_code == 200 and again.json()["results"][0]["status"] == "duplicate"
    seen: list[str] = []
    cursor = 0
    for _ in range(MAX_PARTS + 1):
        page = caller.get(f"/events/parts-1?messages_limit=2&messages_after={cursor}").json()
        seen += [m["reward_id"] for m in page["reward_messages"]]
        assert len(page["reward_messages"]) <= 2
        if page["reward_messages_next"] is None:
            break
        cursor = page["reward_messages_next"]
    assert seen == [f"p{i}" for i in range(MAX_PARTS)]


def test_stats_take_the_bounds_their_message_states(tenants: Tenants) -> None:
    for bounds in ("from=1970-01-01T00:00:00Z&to=1970-01-02T00:00:00Z&bucket=day",
                   "from=2199-12-30T00:00:00Z&to=2199-12-31T00:00:00Z&bucket=day"):  # fmt: skip
        response = tenants.alpha.get(f"/policies/alpha/stats?{bounds}")
        assert response.status_code == 200, response.text
    assert_4xx(tenants.alpha.get("/policies/alpha/stats?from=1969-12-31T00:00:00Z"), 422)


def test_a_key_for_one_store_uses_no_policy(tenants: Tenants) -> None:
    assert tenants.beta.choose("beta", "beta-shop-1").status_code == 200
    before = row_counts(tenants.live.url)
    assert_4xx(tenants.shop.choose("beta", "shop-1"), 403)
    _same_refusal(
        tenants.shop.choose("beta", "shop-1"), tenants.shop.choose("no-such", "shop-1"),
        "beta", "no-such",
    )  # fmt: skip
    assert_4xx(tenants.shop.reward({"event_id": "beta-shop-1", "reward": 1.0}), 404)
    assert_4xx(tenants.shop.get("/events/beta-shop-1"), 404)
    assert tenants.shop.get("/policies").json() == []
    assert row_counts(tenants.live.url) == before


def test_the_policy_list_and_its_cursor_name_only_the_keys_policies(tenants: Tenants) -> None:
    names = [p["name"] for p in tenants.admin.get("/policies").json()]
    assert names[0] == "alpha" and "beta" in names
    page = tenants.beta.get("/policies?limit=1")
    assert [p["name"] for p in page.json()] == ["beta"]
    assert "x-next-cursor" not in page.headers  # no other policy behind it
    walked = tenants.beta.get("/policies?after=0&limit=1000")
    assert [p["name"] for p in walked.json()] == ["beta"]


def test_metrics_show_a_restricted_key_neither_other_tenants_nor_shared_series(
    tenants: Tenants,
) -> None:
    text = tenants.alpha.get("/metrics").text
    assert 'policy="beta"' not in text and "caldec_orders" not in text
    assert "caldec_request_duration_seconds" not in text
    assert 'policy="beta"' in tenants.admin.get("/metrics").text


def test_an_oversized_integer_in_a_named_context_is_a_4xx(tenants: Tenants) -> None:
    before = row_counts(tenants.live.url)
    body = {"policy": "alpha", "event_id": "big-1", "context": {"x": 10**29}}
    assert_4xx(tenants.alpha.post("/choose-arm", body))
    assert row_counts(tenants.live.url) == before
