"""Downloading the public sources (the project's only network I/O)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from caldec.cli.main import app
from caldec.experiments.datasets import fetch_public
from caldec.models.datasets import bandit_tables
from caldec.models.datasets.bandit_tables import DatasetUnavailable
from caldec.models.errors import ModelInputError


def test_fetching_a_public_source_while_offline_fails_with_a_clear_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Port 9 on loopback refuses connections: the same failure an offline machine gives.
    monkeypatch.setitem(
        bandit_tables.PUBLIC_SOURCES, "covertype", "http://127.0.0.1:9/covtype.data.gz"
    )
    with pytest.raises(DatasetUnavailable, match="offline"):
        fetch_public("covertype", tmp_path, timeout=2)
    with pytest.raises(ModelInputError):
        fetch_public("no-such-set", tmp_path)


def test_caldec_data_fetch_offline_is_a_one_line_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(bandit_tables.PUBLIC_SOURCES, "adult", "http://127.0.0.1:9/adult.data")
    result = CliRunner().invoke(app, ["data", "fetch", "adult", "--data-dir", str(tmp_path)])
    assert result.exit_code == 1
    assert "could not download adult" in result.output and "Traceback" not in result.output
