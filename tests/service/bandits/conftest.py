"""Fixtures the bandit domain's test modules share."""

from __future__ import annotations

import pytest


@pytest.fixture
def cli_env(migrated_url: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """The CLI's database: ``CALDEC_DATABASE_URL`` set to the test's migrated database."""
    monkeypatch.setenv("CALDEC_DATABASE_URL", migrated_url)
    return migrated_url
