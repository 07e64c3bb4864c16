from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from caldec.service.app import create_app
from caldec.service.core.settings import Settings


def make_settings(url: str, **overrides: object) -> Settings:
    values: dict[str, object] = {"database_url": url, "scheduler_interval_seconds": 0.0}
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def client(migrated_url: str) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(migrated_url))) as test_client:
        yield test_client
