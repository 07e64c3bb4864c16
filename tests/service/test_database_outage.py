"""The database going away: 503 with Retry-After, no crash, recovery by itself when it returns."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, make_url, text

from caldec.service.app import create_app
from caldec.service.migrate import upgrade
from tests.service.bandits.test_api import choose, create, row_counts
from tests.service.conftest import make_settings


def _set_connections(admin_url: str, name: str, allowed: bool) -> None:
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS {str(allowed).lower()}'))
        if not allowed:  # and cut every open connection, as a restart or failover would
            conn.execute(
                text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = :name AND pid <> pg_backend_pid()"
                ),
                {"name": name},
            )
    admin.dispose()


@pytest.mark.postgres
def test_postgres_outage_gives_503_and_the_service_recovers(
    postgres_server: str, postgres_url: str
) -> None:
    upgrade(postgres_url)
    name = make_url(postgres_url).database
    assert name
    with TestClient(create_app(make_settings(postgres_url))) as client:
        create(client, "p")
        first = choose(client, "p", event_id="before")
        _set_connections(postgres_server, name, allowed=False)
        try:
            for request in (
                lambda: client.post("/choose-arm", json={"policy": "p", "context": [0.1] * 4,
                                                         "event_id": "during"}),
                lambda: client.post("/webhooks/reward",
                                    json={"event_id": first["event_id"], "reward": 1.0}),
                lambda: client.get("/healthz"),
            ):  # fmt: skip
                response = request()
                assert response.status_code == 503, response.text
                assert response.json()["type"] in ("database_unavailable", "unavailable")
            down = client.post("/choose-arm", json={"policy": "p", "context": [0.1] * 4})
            assert down.headers["retry-after"] == "1"
            assert client.get("/livez").status_code == 200  # the process is alive
        finally:
            _set_connections(postgres_server, name, allowed=True)
        # back by itself: no restart, the pool reconnects
        assert client.get("/healthz").status_code == 200
        again = choose(client, "p", event_id="during")  # the retried request goes through
        assert again["event_id"] == "during"
        ok = client.post("/webhooks/reward", json={"event_id": "before", "reward": 1.0})
        assert ok.status_code == 200, ok.text
    counts = row_counts(postgres_url)
    assert counts["decisions"] == 2 and counts["rewards"] == 1  # nothing half-written
