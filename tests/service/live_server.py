"""A real ``caldec serve`` (uvicorn) on SQLite or PostgreSQL for the hostile-input tests, with
the client calls they make; one server per database serves a whole test module."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from caldec.service.core.signatures import HEADER, sign
from caldec.service.migrate import upgrade
from tests.conftest import throwaway_postgres
from tests.service.bandits.test_api import row_counts
from tests.service.test_durability import _free_port, start_server

SECRET = "hostile-test-secret-at-least-32-bytes-long"  # >= 32 bytes (settings.py)
DB_TIMEOUT = 1.0
MAX_POLICIES = 40
ENV = {
    "CALDEC_WEBHOOK_SECRET": SECRET,
    "CALDEC_DB_TIMEOUT_SECONDS": str(DB_TIMEOUT),
    "CALDEC_MAX_POLICIES": str(MAX_POLICIES),
    "CALDEC_MAX_CONNECTIONS": "200",
    "CALDEC_HEADER_TIMEOUT_SECONDS": "2",
    "CALDEC_BODY_TIMEOUT_SECONDS": "2",
    "CALDEC_PAGE_LIMIT": "25",
    "CALDEC_SCHEDULER_INTERVAL_SECONDS": "0.2",
    "CALDEC_LOG_LEVEL": "warning",
}


@dataclass
class Live:
    url: str  # the database
    base: str  # the server
    port: int
    log: Path
    proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        env = {**ENV, "CALDEC_DATABASE_URL": self.url, "CALDEC_PORT": str(self.port)}
        self.proc = start_server(env, self.port, self.log, wait=90)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=20)
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()

    # ------------------------------------------------------------- requests
    def post(self, path: str, body: Any, **kw: Any) -> httpx.Response:
        return httpx.post(f"{self.base}{path}", json=body, timeout=30, **kw)

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return httpx.get(f"{self.base}{path}", timeout=30, **kw)

    def raw_post(self, path: str, raw: bytes, headers: dict[str, Any] | None = None) -> Any:
        return httpx.post(
            f"{self.base}{path}",
            content=raw,
            headers={"content-type": "application/json", **(headers or {})},
            timeout=30,
        )

    def reward(self, body: Any) -> httpx.Response:
        raw = json.dumps(body).encode()
        return self.raw_post("/webhooks/reward", raw, {HEADER: sign(SECRET, raw)})

    def sales(self, body: Any) -> httpx.Response:
        raw = json.dumps(body).encode()
        return self.raw_post("/webhooks/sales", raw, {HEADER: sign(SECRET, raw)})

    def policy(self, name: str, **params: Any) -> dict[str, Any]:
        body = {"name": name, "algorithm": "linucb", "arms": ["a", "b"], "n_features": 2}
        response = self.post("/policies", {**body, **params})
        assert response.status_code == 201, response.text
        return dict(response.json())

    def choose(self, policy: str, context: Any = (0.5, 0.5), **kw: Any) -> httpx.Response:
        return self.post("/choose-arm", {"policy": policy, "context": list(context), **kw})

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


def assert_4xx(response: httpx.Response, *statuses: int) -> None:
    assert response.status_code in (statuses or range(400, 500)), response.text
    body = response.json()
    assert set(body) == {"type", "detail"} and body["detail"], body


DATABASES = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def serve_live(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Live]:
    """The body of a module-scoped fixture parametrised over ``DATABASES``: a migrated
    database, a server on it, and a check that its log has no unhandled error."""
    tmp = tmp_path_factory.mktemp(f"hostile-{request.param}")
    with _database(request, tmp) as url:
        yield from serve_on(url, tmp)


def serve_on(url: str, tmp: Path) -> Iterator[Live]:
    """A server on the database at ``url`` (migrated here) while the caller holds it, and a
    check that its log has no unhandled error."""
    upgrade(url)
    port = _free_port()
    server = Live(url, f"http://127.0.0.1:{port}", port, tmp / "server.log")
    server.start()
    try:
        yield server
    finally:
        server.stop()
    assert "unhandled error" not in server.log_text(), server.log_text()[-3000:]


@contextmanager
def _database(request: pytest.FixtureRequest, tmp: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp / 'hostile.db'}"
        return
    admin = request.getfixturevalue("postgres_server")
    with throwaway_postgres(admin, "caldec_hostile") as url:
        yield url


def unchanged(live: Live, before: dict[str, int]) -> None:
    assert row_counts(live.url) == before
