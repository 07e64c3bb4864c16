"""Issue 12's repros against a real ``caldec serve`` (uvicorn) on SQLite and PostgreSQL: every
hostile request is a 4xx, 401 or 503, never a 500; nothing is half written; a stalled database
leaves ``/livez`` answering; and the server restarts and serves after all of it.

One server per database serves the whole module (start-up costs ~20 s); the tests that restart
it, or hold the database, run last in file order.
"""

from __future__ import annotations

import json
import socket
import sqlite3
import statistics
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, insert, make_url, select, text, update

from caldec.models.persistence import encode_state
from caldec.service.bandits.tables import DecisionRow, ModelVersionRow, PolicyRow, RewardRow
from caldec.service.core.signatures import HEADER, sign
from tests.service.bandits.test_api import row_counts
from tests.service.live_server import (
    DATABASES,
    DB_TIMEOUT,
    MAX_POLICIES,
    SECRET,
    Live,
    assert_4xx,
    serve_live,
    unchanged,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", params=DATABASES)
def live(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Live]:
    yield from serve_live(request, tmp_path_factory)


# ---------------------------------------------------------------------------- magnitudes
def test_overflowing_contexts_are_refused_before_anything_is_written(live: Live) -> None:
    live.policy("pB", ridge=1e6, refactor_every=1)
    before = row_counts(live.url)
    for context in ([1e155, 0.0], [1e200, 1.0], [1e10, 0.0], [-1e10, 0.0]):
        assert_4xx(live.choose("pB", context), 422)
    per_arm = {"policy": "pB", "contexts": {"a": [0.1, 0.1], "b": [1e200, 0.0]}}
    assert_4xx(live.post("/choose-arm", per_arm), 422)
    unchanged(live, before)
    # a bound beyond what keeps the model finite cannot be configured
    assert_4xx(live.post("/policies", {"name": "wide", "algorithm": "linucb", "arms": ["a"],
                                       "n_features": 2, "feature_bound": 1e155}), 422)  # fmt: skip
    assert_4xx(live.post("/policies", {"name": "tiny", "algorithm": "linucb", "arms": ["a"],
                                       "n_features": 2, "ridge": 1e-300}), 422)  # fmt: skip
    # large contexts within a policy's own bound are learned and scored, and stay finite (in
    # several directions: one 1e30 context repeated makes A = I + n x x' singular in float64,
    # and whether that update passes or is refused with a 422 depends on the CPU's rounding)
    live.policy("big", feature_bound=1e30)
    contexts = ([1e30, -1e30], [1e30, 5e29], [-3e29, 1e30], [7e29, 2e29], [-1e30, -4e29])
    for context in contexts:
        decision = live.choose("big", context)
        assert decision.status_code == 200, decision.text
        reward = live.reward({"event_id": decision.json()["event_id"], "reward": 1e12})
        assert reward.is_success, reward.text
    scores = live.choose("big", [1e30, 1e30]).json()["scores"]
    assert all(np.isfinite([s["mean"], s["std"], s["ucb"]]).all() for s in scores)


def test_huge_and_out_of_range_rewards_are_refused_and_write_nothing(live: Live) -> None:
    live.policy("pR", reward_range=[-1.0, 1.0])
    event = live.choose("pR").json()["event_id"]
    before = row_counts(live.url)
    for value in (1e308, 2.0, -1.5, 1e13):
        assert_4xx(live.reward({"event_id": event, "reward": value}), 422)
    for raw in (b'{"event_id": "%s", "reward": 1e999}', b'{"event_id": "%s", "reward": NaN}'):
        body = raw % event.encode()
        assert_4xx(live.raw_post("/webhooks/reward", body, {HEADER: sign(SECRET, body)}), 422)
    batch = {"events": [{"event_id": event, "reward": 0.5}, {"event_id": event, "reward": 9.0}]}
    assert_4xx(live.reward(batch))
    unchanged(live, before)
    assert live.reward({"event_id": event, "reward": 1.0}).status_code == 200
    assert live.choose("pR").status_code == 200
    assert_4xx(live.post("/policies", {"name": "bad-range", "algorithm": "linucb", "arms": ["a"],
                                       "n_features": 1, "reward_range": [1, 0]}), 422)  # fmt: skip


def test_strings_and_booleans_are_not_numbers(live: Live) -> None:
    base = {"name": "strict", "algorithm": "linucb", "arms": ["a"], "n_features": 2}
    for bad in ({"n_features": "2"}, {"n_features": True}, {"alpha": "1"}, {"alpha": True},
                {"estimate_noise": "yes"}, {"estimate_noise": 1}, {"seed": 1.5}):  # fmt: skip
        assert_4xx(live.post("/policies", {**base, **bad}), 422)
    live.policy("strict")
    event = live.choose("strict").json()["event_id"]
    for reward in (True, "1", None, [1.0], {"v": 1}):
        assert_4xx(live.reward({"event_id": event, "reward": reward}), 422)
    for context in ([True, False], ["1", "2"], [None, 1.0]):
        assert_4xx(live.choose("strict", context), 422)
    day = {"item": "i1", "inventory": [0.0, 0.0, 0.0], "planner": "heuristic"}
    for date in ("0001-01-01", "9999-12-31", 20240101, "2024-02-30"):
        assert_4xx(live.post("/order", {**day, "date": date}), 422)
    assert_4xx(live.post("/order", {**day, "date": "2024-01-01", "inventory": [1e308, 0, 0]}))
    assert_4xx(live.sales({"event_id": "e1", "demand": 1.0, "waste": 1e308}), 422)
    assert_4xx(live.sales({"event_id": "e1", "demand": "3"}), 422)


def test_nul_and_control_characters_never_reach_the_database(live: Live) -> None:
    before = row_counts(live.url)
    for arms in (["a\u0000"], ["a\n"], ["a b"], ["\u202e"], ["a/b"]):
        body = {"name": "arms", "algorithm": "linucb", "arms": arms, "n_features": 1}
        assert_4xx(live.post("/policies", body), 422)
    for name in ("p\u0000", "p\u0007", "x" * 101):
        body = {"name": name, "algorithm": "linucb", "arms": ["a"], "n_features": 1}
        assert_4xx(live.post("/policies", body), 422)
    for path in ("/policies/%00", "/policies/a%00b", "/policies/%0a/versions"):
        assert_4xx(live.get(path), 404)
    assert_4xx(live.post("/policies/a%00b/refit", {}), 404)
    order = {"item": "i1", "store": "s\u0000", "date": "2024-01-01", "inventory": [0, 0, 0]}
    assert_4xx(live.post("/order", order), 422)
    assert_4xx(live.post("/order", {**order, "store": "s1", "item": "i\u0000"}), 422)
    assert_4xx(live.sales({"event_id": "e\u0000", "demand": 1.0}), 422)
    assert_4xx(live.reward({"event_id": "e\u0000", "reward": 1.0}), 422)
    unchanged(live, before)
    # NUL-bearing requests racing good ones: refused at the boundary, the good ones all commit
    # (a row the database itself refuses fails alone in its batch: test_group_commit.py)
    live.policy("mixed")

    def one(i: int) -> int:
        if i % 5 == 4:
            return live.choose("mixed", event_id=f"bad\u0000{i}").status_code
        return live.choose("mixed", event_id=f"good-{i}").status_code

    with ThreadPoolExecutor(16) as pool:
        codes = list(pool.map(one, range(360)))
    assert codes.count(200) == 288 and codes.count(422) == 72, codes
    assert row_counts(live.url)["decisions"] == before["decisions"] + 288


def test_malformed_signatures_are_all_401(live: Live) -> None:
    live.policy("signed")
    event = live.choose("signed").json()["event_id"]
    raw = json.dumps({"event_id": event, "reward": 1.0}).encode()
    good = sign(SECRET, raw)
    stamp = good.split(",")[0]
    for header in ("t=1" + "0" * 400, f"{stamp},v1=é", "v1=" + "0" * 64, "t=", "t=1e9,v1=00",
                   f"{stamp},v1=" + "0" * 5000, ",,,,", f"{stamp},v1={'ä' * 64}", "t=-1,v1=0",
                   f"{stamp},v1=" + good.split("v1=")[1].upper()):  # fmt: skip
        response = live.raw_post("/webhooks/reward", raw, {HEADER: header.encode()})
        assert_4xx(response, 401, 413)
    assert live.raw_post("/webhooks/reward", raw, {HEADER: good}).status_code == 200


# ---------------------------------------------------------------------------- refits
def test_concurrent_refits_of_one_policy_store_one_version(live: Live) -> None:
    rng = np.random.default_rng(0)
    cal = "cal-refit"
    live.policy(cal, algorithm="callinucb", refit_every_n=10_000_000)
    for _ in range(80):
        decision = live.choose(cal, rng.normal(size=2)).json()
        assert live.reward({"event_id": decision["event_id"], "reward": rng.normal()}).is_success
    before = len(live.get(f"/policies/{cal}/versions").json())
    with ThreadPoolExecutor(20) as pool:
        results = list(pool.map(lambda _: live.post(f"/policies/{cal}/refit", {}), range(20)))
    assert all(r.status_code in (200, 409) for r in results), [r.text for r in results]
    after = len(live.get(f"/policies/{cal}/versions").json())
    # 20 requests at once: they join the running refit, or get its answer (nothing new was
    # logged), instead of fitting the same data again
    assert after - before <= 1, (before, after)
    answers = {json.dumps(r.json(), sort_keys=True) for r in results}
    assert len(answers) == 1, answers


# ---------------------------------------------------------------------------- connections
def test_idle_and_slow_connections_do_not_starve_the_server(live: Live) -> None:
    idle = []
    try:
        for _ in range(600):  # 3x CALDEC_MAX_CONNECTIONS, none of them sending a byte
            s = socket.create_connection(("127.0.0.1", live.port))
            idle.append(s)
        latencies = []
        for _ in range(50):
            started = time.perf_counter()
            assert httpx.get(f"{live.base}/livez", timeout=5).status_code == 200
            latencies.append(time.perf_counter() - started)
        assert statistics.quantiles(latencies, n=20)[-1] < 0.5, latencies
    finally:
        for s in idle:
            s.close()
    # a request that drips its headers is cut off at the header deadline
    s = socket.create_connection(("127.0.0.1", live.port))
    s.settimeout(10)
    started = time.monotonic()
    s.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\n")
    try:
        while s.recv(1024):
            pass
    except (ConnectionResetError, TimeoutError):
        pass
    assert time.monotonic() - started < 6
    s.close()
    # a body that drips in is answered 408 at the body deadline
    s = socket.create_connection(("127.0.0.1", live.port))
    s.sendall(b"POST /choose-arm HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Content-Length: 100\r\n\r\n{")  # fmt: skip
    started = time.monotonic()
    s.settimeout(0.2)
    answer = b""
    while time.monotonic() - started < 8 and not answer:
        try:
            s.sendall(b" ")
            answer = s.recv(4096)
        except TimeoutError:
            continue
        except (ConnectionResetError, BrokenPipeError):
            break
    s.close()
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert time.monotonic() - started < 6
    assert live.log_text().count("out of system resource") < 10


# ---------------------------------------------------------------------------- a stalled database
@contextmanager
def _stalled(url: str, seconds: float) -> Iterator[None]:
    """Hold an exclusive lock on the decisions table (PostgreSQL) or the whole file (SQLite)."""
    ready = threading.Event()

    def hold() -> None:
        if url.startswith("sqlite"):
            conn = sqlite3.connect(make_url(url).database or "", isolation_level=None)
            conn.execute("BEGIN EXCLUSIVE")
            ready.set()
            time.sleep(seconds)
            conn.execute("COMMIT")
            conn.close()
        else:
            engine = create_engine(url)
            with engine.connect() as conn:
                conn.execute(text("LOCK TABLE decisions IN ACCESS EXCLUSIVE MODE"))
                conn.execute(text("LOCK TABLE rewards IN ACCESS EXCLUSIVE MODE"))
                ready.set()
                time.sleep(seconds)
                conn.commit()
            engine.dispose()

    holder = threading.Thread(target=hold)
    holder.start()
    assert ready.wait(10)
    try:
        yield
    finally:
        holder.join()


def test_a_stalled_database_gives_503_in_time_and_livez_keeps_answering(live: Live) -> None:
    live.policy("stall")
    known = live.choose("stall").json()["event_id"]
    livez: list[float] = []
    results: dict[str, Any] = {}
    stop = threading.Event()

    def probe() -> None:
        with httpx.Client(timeout=10) as client:
            while not stop.is_set():
                started = time.perf_counter()
                assert client.get(f"{live.base}/livez").status_code == 200
                livez.append(time.perf_counter() - started)
                time.sleep(0.01)

    def decide() -> None:
        started = time.perf_counter()
        response = live.choose("stall", event_id="during-stall")
        results["choose"] = (response, time.perf_counter() - started)

    def reward() -> None:
        started = time.perf_counter()
        response = live.reward({"event_id": known, "reward": 1.0})
        results["reward"] = (response, time.perf_counter() - started)

    with _stalled(live.url, 6.0):
        prober = threading.Thread(target=probe)
        prober.start()
        workers = [threading.Thread(target=f) for f in (decide, reward)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(30)
        time.sleep(0.5)
        stop.set()
        prober.join()
    for kind in ("choose", "reward"):
        response, seconds = results[kind]
        assert response.status_code == 503, (kind, response.text)
        assert response.json()["type"] == "database_unavailable"
        assert response.headers["retry-after"]
        assert seconds < DB_TIMEOUT + 2.5, (kind, seconds)
    assert len(livez) > 50
    p99 = float(np.quantile(livez, 0.99))
    assert p99 < 0.05, f"/livez p99 {p99 * 1000:.1f} ms while the database was stalled"
    # the database is back: the retried requests go through
    again = live.choose("stall", event_id="during-stall")
    assert again.status_code in (200, 409), again.text  # 409: the stalled write landed late
    assert live.reward({"event_id": known, "reward": 1.0}).status_code == 200


# ---------------------------------------------------------------------------- quotas (fills up)
def test_quotas_and_cursor_paging(live: Live) -> None:
    have = len(live.get("/policies?limit=25").json())
    page = live.get("/policies", params={"limit": 2})
    assert page.status_code == 200 and len(page.json()) == 2
    cursor = page.headers["x-next-cursor"]
    assert 'rel="next"' in page.headers["link"]
    names = [p["name"] for p in page.json()]
    while cursor:
        page = live.get("/policies", params={"limit": 2, "after": cursor})
        names += [p["name"] for p in page.json()]
        cursor = page.headers.get("x-next-cursor")
    assert len(names) == len(set(names)) >= have
    assert len(live.get("/policies", params={"limit": 10_000}).json()) <= 25  # CALDEC_PAGE_LIMIT
    # policies up to CALDEC_MAX_POLICIES, then 409 quota_exceeded with nothing written
    made = len(names)
    while made < MAX_POLICIES:
        live.policy(f"filler-{made}")
        made += 1
    before = row_counts(live.url)
    over = live.post("/policies", {"name": "one-too-many", "algorithm": "linucb",
                                   "arms": ["a"], "n_features": 1})  # fmt: skip
    assert_4xx(over, 409)
    assert over.json()["type"] == "quota_exceeded"
    unchanged(live, before)


# ---------------------------------------------------------------------------- restarts
def test_poisoned_rows_are_quarantined_and_the_server_restarts_and_serves(live: Live) -> None:
    live.stop()
    engine = create_engine(live.url)
    with engine.begin() as conn:
        policies = {r.name: r for r in conn.execute(select(PolicyRow.id, PolicyRow.name))}
        pid = policies["pB"].id
        # a logged reward the model cannot learn (as an older server could have written it),
        # and a policy whose stored state cannot be read
        decision = conn.execute(
            insert(DecisionRow).returning(DecisionRow.id),
            [
                {
                    "event_id": "poison-1",
                    "policy_id": pid,
                    "context": [1e200, 1e200],
                    "arm": "a",
                    "arm_index": 0,
                    "scores": [],
                    "model_version": 1,
                    "is_calibration": False,
                    "created_at": _now(),
                }
            ],  # fmt: skip
        ).scalar_one()
        conn.execute(insert(RewardRow), [{"decision_id": decision, "policy_id": pid,
                                          "reward": 0.0, "created_at": _now()}])  # fmt: skip
        broken = policies["strict"].id
        conn.execute(
            update(ModelVersionRow)
            .where(ModelVersionRow.policy_id == broken)
            .values(state=encode_state({"A": np.full((3, 3, 3), np.nan)}))
        )
    engine.dispose()
    live.start()
    pb = live.get("/policies/pB").json()
    assert pb["status"] == "serving" and pb["counts"]["quarantined_rewards"] == 1
    assert live.choose("pB").status_code == 200
    unavailable = live.choose("strict")
    assert unavailable.status_code == 503 and unavailable.json()["type"] == "policy_unavailable"
    assert live.get("/policies/strict").json()["status"] == "unavailable"
    assert all(p["name"] != "strict" or p["status"] == "unavailable"
               for p in live.get("/policies").json())  # fmt: skip
    for name in ("pR", "mixed", "big"):
        assert live.choose(name).status_code == 200
    metrics = live.get("/metrics").text
    assert 'caldec_quarantined_rewards_total{policy="pB"} 1.0' in metrics
    # and once more: the quarantined row is skipped, not retried, on the next start
    live.restart()
    assert live.get("/policies/pB").json()["counts"]["quarantined_rewards"] == 1
    assert live.choose("pB").status_code == 200


def _now() -> Any:
    from caldec.service.core.db import utcnow

    return utcnow()
