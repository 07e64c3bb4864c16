from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select

from caldec.service.app import create_app
from caldec.service.core.settings import Settings


def fetch_all(url: str, statement: Any) -> list[Any]:
    """The rows ``statement`` selects in the database at ``url`` (on an engine of its own)."""
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return list(conn.execute(statement).all())
    finally:
        engine.dispose()


def count_rows(url: str, table: Any) -> int:
    """How many rows ``table`` (a mapped class) holds in the database at ``url``."""
    return int(fetch_all(url, select(func.count()).select_from(table))[0][0] or 0)


def make_settings(url: str, **overrides: object) -> Settings:
    values: dict[str, object] = {"database_url": url, "scheduler_interval_seconds": 0.0}
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def client(migrated_url: str) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(migrated_url))) as test_client:
        yield test_client
