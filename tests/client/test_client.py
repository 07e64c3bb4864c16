"""``caldec.client`` against a real ``caldec serve`` (uvicorn on SQLite, signed webhooks), and
its retry rule against a real HTTP peer that fails first."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest

from caldec.client import (
    AsyncClient,
    Client,
    Conflict,
    ConnectionFailed,
    InvalidInput,
    NotFound,
    Unauthorized,
)
from tests.service.live_server import SECRET, Live, serve_on
from tests.service.test_durability import _free_port


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("client")
    yield from serve_on(f"sqlite:///{tmp / 'client.db'}", tmp)


def test_the_client_drives_a_policy_from_creation_to_rollback(live: Live) -> None:
    with Client(live.base, webhook_secret=SECRET) as caldec:
        caldec.create_policy("c1", "callinucb", ["a", "b", "c"], 2, exploration="softmax")
        first = caldec.choose_arm("c1", context=[0.5, -0.5])
        assert first.arm in {"a", "b", "c"} and 0 < first.probability <= 1
        assert [s.arm for s in first.scores] == ["a", "b", "c"] and not first.replayed
        ack = caldec.reward(first.event_id, 1.5)
        assert ack.accepted == 1 and ack.results[0].status == "recorded"
        assert caldec.reward(first.event_id, 1.5).results[0].status == "duplicate"  # a retry
        again = caldec.choose_arm("c1", context=[0.5, -0.5], event_id=first.event_id)
        assert again.replayed and again.arm == first.arm and again.scores == first.scores
        event = caldec.event(first.event_id)
        assert event["reward"]["reward"] == 1.5 and event["arm"] == first.arm
        for i in range(20):
            d = caldec.choose_arm("c1", context=[0.1 * i, 1.0])
            caldec.reward(d.event_id, float(i % 3))
        assert caldec.get_policy("c1")["counts"]["rewards"] == 21
        refit = caldec.refit("c1")  # 21 rewards: enough to fit a candidate, whatever its fate
        (attempt,) = caldec.refits("c1")
        assert attempt["accepted"] == refit["accepted"] and refit["detail"]
        assert attempt["model_version"] == refit["model_version"]
        stats = caldec.stats("c1", bucket="minute")
        assert sum(b["decisions"] for b in stats["buckets"]) == 21  # the replay logs none
        rows = list(caldec.log("c1", format="obp"))
        assert len(rows) == 21 and {"action", "reward", "pscore"} <= set(rows[0])
        caldec.add_arm("c1", "d")
        assert caldec.get_policy("c1")["arms"] == ["a", "b", "c", "d"]
        caldec.retire_arm("c1", "d")
        assert caldec.rollback("c1", 1)["model_version"] == len(caldec.versions("c1"))
        assert caldec.versions("c1")[-1]["reason"] == "rollback"
        assert caldec.healthz()["status"] == "ok" and caldec.livez()
        assert caldec.pending("c1")["window_seconds"] is None  # no reward window
        uniform = {"name": "u", "algorithm": "uniform"}
        job = caldec.create_evaluation("c1", candidates=[uniform])
        try:
            cancelled = caldec.cancel_evaluation("c1", job["id"])
            assert cancelled["status"] == "cancelled"
        except Conflict:  # it finished first: a finished one cannot be cancelled
            assert caldec.evaluation("c1", job["id"])["status"] in {"done", "failed"}
        assert caldec.evaluation("c1", job["id"])["id"] == job["id"]
        assert "caldec_decisions_total" in caldec.metrics()


def test_the_client_adds_and_describes_a_hybrid_policys_arms(live: Live) -> None:
    with Client(live.base, webhook_secret=SECRET) as caldec:
        features = {"a": [1.0, 0.0], "b": [0.0, 1.0]}
        policy = caldec.create_policy(
            "hy", "linucb", ["a", "b"], 2, model="hybrid", arm_features=features
        )
        assert policy["params"]["model"] == "hybrid"
        assert caldec.add_arm("hy", "c", features=[0.5, 0.5])["arms"] == ["a", "b", "c"]
        described = caldec.describe_arm("hy", "c", [0.2, 0.8])
        assert described["params"]["arm_features"][-1] == [0.2, 0.8]
        with pytest.raises(InvalidInput, match="needs its features"):
            caldec.add_arm("hy", "d")


def test_the_client_raises_typed_errors(live: Live) -> None:
    with Client(live.base, webhook_secret=SECRET) as caldec:
        caldec.create_policy("c2", "linucb", ["a", "b"], 2)
        with pytest.raises(Conflict) as taken:
            caldec.create_policy("c2", "linucb", ["a", "b"], 2)
        assert taken.value.status == 409 and taken.value.type == "conflict"
        with pytest.raises(NotFound):
            caldec.choose_arm("nope", context=[0.0, 0.0])
        with pytest.raises(InvalidInput) as bad:
            caldec.choose_arm("c2", context=[1e308, 0.0])
        assert "feature_bound" in bad.value.detail
        with pytest.raises(NotFound):
            caldec.event("no-such-event")
    with Client(live.base) as unsigned, pytest.raises(Unauthorized):
        unsigned.reward("whatever", 1.0)


def test_the_client_sends_typed_order_bodies_the_server_accepts(live: Live) -> None:
    """The order methods' bodies pass the server's validation (this server has no demand
    model, so a valid order is 409 no_demand_model, an invalid one 422)."""
    shelf = {"item": "milk", "inventory": [3.0, 0.0, 0.0], "history": [5.0] * 14}
    with Client(live.base) as caldec:
        with pytest.raises(Conflict) as single:
            caldec.order("milk", [3.0, 0.0, 0.0], "2026-12-21", pipeline=[], history=[5.0] * 14)
        with pytest.raises(Conflict) as batch:
            caldec.orders("2026-12-21", [shelf], store="s1", parameters={"lead_time": 1})
        with pytest.raises(Conflict) as whatif:
            caldec.evaluate_orders("2026-12-21", [{**shelf, "quantity": 4}])
        for answer in (single, batch, whatif):
            assert answer.value.type == "no_demand_model", answer.value.detail
        with pytest.raises(InvalidInput) as bad:
            caldec.order("milk", [3.0], "2026-13-40")
        assert "date" in bad.value.detail


def test_the_client_lists_every_policy_across_pages(live: Live) -> None:
    with Client(live.base, webhook_secret=SECRET) as caldec:
        for i in range(30):  # the server pages by 25
            caldec.create_policy(f"page-{i:02d}", "linucb", ["a"], 1)
        names = [p["name"] for p in caldec.list_policies()]
        assert {f"page-{i:02d}" for i in range(30)} <= set(names)
        assert len(names) == len(set(names))


def test_the_async_client_makes_the_same_calls(live: Live) -> None:
    async def run() -> tuple[Any, Any, list[str]]:
        async with AsyncClient(live.base, webhook_secret=SECRET) as caldec:
            await caldec.create_policy("c3", "callinucb", ["a", "b"], 2)
            decision = await caldec.choose_arm("c3", context=[0.2, 0.3])
            ack = await caldec.reward(decision.event_id, 0.5)
            names = [p["name"] async for p in caldec.list_policies()]
            return decision, ack, names

    decision, ack, names = asyncio.run(run())
    assert decision.arm in {"a", "b"} and ack.accepted == 1 and "c3" in names


class _FlakyPeer(BaseHTTPRequestHandler):
    """Answers 503 (Retry-After: 0) to the first request, then a decision; keeps the bodies."""

    bodies: list[dict[str, Any]] = []

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).bodies.append(body)
        if len(type(self).bodies) == 1:
            self._answer(503, {"type": "database_unavailable", "detail": "try again"}, "0")
            return
        answer = {"event_id": body["event_id"], "arm": "a", "probability": 1.0,
                  "model_version": 1, "scores": []}  # fmt: skip
        self._answer(200, answer, None)

    def _answer(self, status: int, body: dict[str, Any], retry_after: str | None) -> None:
        raw = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(raw)))
        if retry_after is not None:
            self.send_header("Retry-After", retry_after)
        self.end_headers()
        self.wfile.write(raw)

    def log_message(self, *_: Any) -> None:
        pass


def test_a_retried_decision_repeats_its_event_id() -> None:
    """The client makes the event id before the first try, so the retry after a 503 is the
    same request (the server would answer it from the log had the first one been logged)."""
    peer = ThreadingHTTPServer(("127.0.0.1", 0), _FlakyPeer)
    thread = threading.Thread(target=peer.serve_forever, daemon=True)
    thread.start()
    waits: list[float] = []
    try:
        url = f"http://127.0.0.1:{peer.server_address[1]}"
        with Client(url, sleep=waits.append) as caldec:
            decision = caldec.choose_arm("p", context=[0.0])
    finally:
        peer.shutdown()
    bodies = _FlakyPeer.bodies
    assert len(bodies) == 2 and bodies[0] == bodies[1] and bodies[0]["event_id"]
    assert decision.event_id == bodies[0]["event_id"] and waits == [0.0]


def test_a_server_that_never_answers_is_connection_failed_after_the_retries() -> None:
    waits: list[float] = []
    url = f"http://127.0.0.1:{_free_port()}"
    caldec = Client(url, retries=3, backoff=0.5, sleep=waits.append)
    with caldec, pytest.raises(ConnectionFailed) as failed:
        caldec.choose_arm("p", context=[0.0])
    assert waits == [0.5, 1.0, 2.0]
    assert str(failed.value).startswith(f"connection_failed: no answer from {url}")
    assert failed.value.status == 0 and failed.value.type == "connection_failed"


def test_every_endpoint_is_a_method_of_each_client_blocking_or_awaited() -> None:
    """Written once (caldec/client/_endpoints.py), an endpoint is a real method of both
    clients: the same signature, a coroutine function on AsyncClient, and mockable."""
    import inspect
    from unittest import mock

    for name in ("get_policy", "choose_arm", "reward", "versions", "order", "metrics"):
        sync, awaited = getattr(Client, name), getattr(AsyncClient, name)
        assert inspect.signature(sync) == inspect.signature(awaited)
        assert not inspect.iscoroutinefunction(sync) and inspect.iscoroutinefunction(awaited)
        assert sync.__qualname__ == f"Client.{name}" and sync.__doc__ == awaited.__doc__
    assert str(inspect.signature(Client.get_policy)) == "(self, name: 'str') -> 'JSON'"
    fake = mock.create_autospec(Client, instance=True)
    fake.get_policy("p")
    fake.get_policy.assert_called_once_with("p")
    with pytest.raises(TypeError):
        fake.get_policy("p", "extra")


def test_the_readme_lists_every_client_method_and_no_other() -> None:
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    table = readme.split("Its methods, one per endpoint", 1)[1].split("\n\n", 2)[1]
    listed = set(re.findall(r"`([a-z_]+)[(`]", table))
    public = {n for n in dir(Client) if not n.startswith("_") and callable(getattr(Client, n))}
    assert listed == public - {"close"}
