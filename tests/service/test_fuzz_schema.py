"""Schemathesis against the OpenAPI schema of a real uvicorn server: no input makes a 5xx,
and every answer is one the schema documents (status, content type, body).

Every operation gets up to ``EXAMPLES`` generated cases (valid and invalid bodies, path and
query parameters); the last test checks that at least 1,000 cases ran in all.
"""

from __future__ import annotations

import contextlib

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Flaky
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from caldec.service.migrate import upgrade
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow

EXAMPLES = 200
TRUTHFUL = [status_code_conformance, content_type_conformance, response_schema_conformance]
CALLS: list[int] = []


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("fuzz")
    url = f"sqlite:///{tmp / 'fuzz.db'}"
    upgrade(url)
    port = _free_port()
    with server(url, port, tmp / "server.log", scheduler=0.2):
        base = f"http://127.0.0.1:{port}"
        for algorithm in ("linucb", "callinucb"):
            body = {"name": algorithm, "algorithm": algorithm, "arms": ["a", "b"], "n_features": 2}
            assert httpx.post(f"{base}/policies", json=body).status_code == 201
        yield base


def _operations(base_url: str) -> list:
    loaded = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    return [result.ok() for result in loaded.get_all_operations()]


def test_no_input_makes_a_server_error(base_url: str) -> None:
    # schemathesis's own pytest plugin does not run under pytest 9, so drive its hypothesis
    # strategies directly, one property per operation
    operations = _operations(base_url)
    assert len(operations) >= 10
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        def check(case) -> None:
            response = case.call(base_url=base_url, timeout=30)
            CALLS.append(response.status_code)
            where = f"{case.method} {case.formatted_path}"
            assert response.status_code < 500, f"{where}: {response.text[:500]}"
            content_type = response.headers.get("content-type", [""])
            if isinstance(content_type, list):
                content_type = content_type[0] if content_type else ""
            if response.status_code >= 400 and content_type.startswith("application/json"):
                assert set(response.json()) == {"type", "detail"}, where
            # the schema tells the truth: the status is documented, and so is the body's shape
            case.validate_response(response, checks=TRUTHFUL)

        check()


def test_at_least_a_thousand_cases_ran() -> None:
    assert len(CALLS) >= 1000, len(CALLS)
    assert any(code < 300 for code in CALLS) and any(400 <= code < 500 for code in CALLS)


STATEFUL_CASES = 5000
STATEFUL: list[int] = []
SERVER_ERRORS: list[str] = []
SUCCESSES: dict[str, int] = {}
DECISIONS_SEEN: list[int] = []
MADE: list[str] = []
REWARDS_SEEN: list[int] = []
CALLS_BY_OPERATION: dict[str, int] = {}


def test_stateful_runs_through_create_decide_and_reward_make_no_server_error(
    base_url: str,
) -> None:
    """Schemathesis's state machine follows the schema's OpenAPI links (a created policy's
    name into /choose-arm and GET /policies/{name}, a decision's event_id into the reward
    webhook), so later calls reach real policies and events, not only 404s."""
    # the log export, the evaluation jobs, the arm changes, rollback, reset, archive, stats and
    # events are fuzzed by the stateless test above and have their own tests (test_logs.py,
    # test_arms.py, test_rollback_and_events.py in tests/service/bandits); left
    # out here so that the machine's steps reach decisions and their rewards often enough
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json").exclude(
        path_regex=r"/(log|evaluations|arms|rollback|reset|archive|unarchive|stats|events)"
    )

    class Machine(schema.as_state_machine()):  # type: ignore[misc]
        def get_call_kwargs(self, case) -> dict:
            return {"base_url": base_url, "timeout": 30}

        def before_call(self, case) -> None:
            # Random bodies seldom make a valid policy, and a random context seldom has its
            # policy's length. So every other create is a valid 2-feature policy, and every
            # decision on such a policy (or every other decision) gets a 2-value context made
            # from the generated values: decisions, and the rewards linked to them, succeed
            # often enough to test what follows them. The other half stays as generated.
            if case.method != "POST" or not isinstance(case.body, dict):
                return
            if case.path == "/policies":
                MADE.append(f"fz{len(MADE)}")
                if len(MADE) % 2 == 0:
                    algorithm = ("linucb", "callinucb")[len(MADE) % 4 // 2]
                    case.body = {"name": MADE[-1], "algorithm": algorithm, "arms": ["a", "b"],
                                 "n_features": 2}  # fmt: skip
            elif case.path == "/choose-arm":
                DECISIONS_SEEN.append(1)
                policy = case.body.get("policy")
                ours = isinstance(policy, str) and policy.startswith("fz") and policy in MADE
                if ours or len(DECISIONS_SEEN) % 2 == 0:
                    drawn = case.body.get("context")
                    if not isinstance(drawn, list):  # a generated scalar or object
                        drawn = []
                    values = [
                        max(-10.0, min(10.0, float(v)))
                        for v in drawn
                        if isinstance(v, float | int) and not isinstance(v, bool)
                    ][:2]
                    if not ours:
                        policy = ("linucb", "callinucb")[len(DECISIONS_SEEN) % 4 // 2]
                    case.body = {"policy": policy, "context": (values + [0.5, -0.5])[:2]}
            elif case.path == "/webhooks/reward":
                REWARDS_SEEN.append(1)
                event = case.body.get("event_id")
                if isinstance(event, str) and len(REWARDS_SEEN) % 2 == 0:
                    drawn = case.body.get("reward")
                    value = drawn if isinstance(drawn, float) and abs(drawn) < 1e6 else 1.0
                    case.body = {"event_id": event, "reward": value}

        def validate_response(self, response, case, **kwargs) -> None:
            STATEFUL.append(response.status_code)
            CALLS_BY_OPERATION[f"{case.method} {case.path}"] = (
                CALLS_BY_OPERATION.get(f"{case.method} {case.path}", 0) + 1
            )
            where = f"{case.method} {case.formatted_path}"
            if response.status_code < 300:
                SUCCESSES[f"{case.method} {case.path}"] = (
                    SUCCESSES.get(f"{case.method} {case.path}", 0) + 1
                )
            if response.status_code >= 500:
                SERVER_ERRORS.append(f"{where}: {response.text[:300]}")
            shape_ok = not (response.status_code >= 400 and response.text.startswith("{")) or (
                set(response.json()) == {"type", "detail"}
            )
            if not shape_ok:
                SERVER_ERRORS.append(f"{where}: error body {response.text[:200]}")
            assert response.status_code < 500, f"{where}: {response.text[:500]}"
            assert shape_ok, where

    runs = 0
    while len(STATEFUL) < STATEFUL_CASES and runs < 200:
        runs += 1
        # a Flaky: the server answered differently than on an earlier draw (a policy created
        # by then), which ends that run; the next goes on. Server errors are recorded first.
        with contextlib.suppress(Flaky):
            Machine.run(
                settings=settings(
                    max_examples=50,
                    stateful_step_count=10,
                    phases=[Phase.generate],  # a live server's state changes: no replays
                    deadline=None,
                    derandomize=False,  # each run explores afresh (the server keeps its state)
                    suppress_health_check=list(HealthCheck),
                    database=None,
                )
            )
    assert not SERVER_ERRORS, SERVER_ERRORS[:5]
    assert len(STATEFUL) >= STATEFUL_CASES, len(STATEFUL)
    # the links are followed: decisions on created policies, rewards for their events
    for operation, least in (
        ("POST /policies", 200),
        ("POST /choose-arm", 100),
        ("POST /webhooks/reward", 20),
    ):
        assert SUCCESSES.get(operation, 0) >= least, f"{SUCCESSES} of {CALLS_BY_OPERATION}"
    print(f"stateful: {len(STATEFUL)} calls, {runs} runs, successes {SUCCESSES}")
