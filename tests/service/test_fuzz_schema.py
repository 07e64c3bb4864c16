"""Schemathesis against the OpenAPI schema of a real uvicorn server: no input makes a 5xx.

Every operation gets up to ``EXAMPLES`` generated cases (valid and invalid bodies, path and
query parameters); the last test checks that at least 1,000 cases ran in all.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from service.migrate import upgrade
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow

EXAMPLES = 200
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

        check()


def test_at_least_a_thousand_cases_ran() -> None:
    assert len(CALLS) >= 1000, len(CALLS)
    assert any(code < 300 for code in CALLS) and any(400 <= code < 500 for code in CALLS)
