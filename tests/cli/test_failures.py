"""Expected failures of the installed ``caldec`` script: one line on stderr, a non-zero exit,
no traceback (``--debug`` shows it), and no empty database left behind (cli/failures.py)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

CALDEC = Path(sys.executable).parent / "caldec"


def _caldec(cwd: Path, *args: str, url: str | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CALDEC_DATABASE_URL": url or f"sqlite:///{cwd / 'caldec.db'}"}
    env.pop("CALDEC_DATA_DIR", None)
    return subprocess.run(
        [str(CALDEC), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def _one_line_failure(result: subprocess.CompletedProcess[str], code: int, says: str) -> None:
    assert result.returncode == code, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert says in lines[0] and "Traceback" not in result.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module", autouse=True)
def _installed() -> None:
    if not CALDEC.exists():
        pytest.skip(f"no installed caldec script at {CALDEC}")


def test_a_database_without_tables_says_run_migrate_and_leaves_no_file(tmp_path: Path) -> None:
    result = _caldec(tmp_path, "keys", "list")
    _one_line_failure(result, 1, "run `caldec migrate` first")
    assert not (tmp_path / "caldec.db").exists()
    debug = _caldec(tmp_path, "keys", "list", "--debug")
    assert debug.returncode == 1 and "Traceback" in debug.stderr


def test_a_new_database_file_is_announced(tmp_path: Path) -> None:
    result = _caldec(tmp_path, "migrate")
    assert result.returncode == 0
    assert f"created a new SQLite database at {tmp_path / 'caldec.db'}" in result.stderr
    assert "created a new" not in _caldec(tmp_path, "migrate").stderr


def test_an_unreachable_database_is_one_line(tmp_path: Path) -> None:
    url = f"postgresql+psycopg://postgres@127.0.0.1:{_free_port()}/none?connect_timeout=3"
    _one_line_failure(_caldec(tmp_path, "keys", "list", url=url), 1, "cannot use the database")


def test_an_unreachable_server_is_one_line(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    result = _caldec(
        tmp_path, "replay", "bandit", "--dataset", "synthetic", "--policy", "callinucb-a1",
        "--url", url, "--out", str(tmp_path / "r.json"),
    )  # fmt: skip
    _one_line_failure(result, 1, f"cannot reach {url}")


def test_unknown_policies_and_bad_dates_are_one_line(tmp_path: Path) -> None:
    assert _caldec(tmp_path, "migrate").returncode == 0
    keys = _caldec(tmp_path, "keys", "create", "--name", "x", "--scope", "admin", "--policy", "no")
    _one_line_failure(keys, 2, "unknown policy: no")
    assert "cdk_" not in keys.stdout
    export = _caldec(tmp_path, "export", "--policy", "no", "--out", str(tmp_path / "x.jsonl"))
    _one_line_failure(export, 2, "unknown policy 'no'")
    date = _caldec(
        tmp_path, "export", "--policy", "no", "--out", str(tmp_path / "x.jsonl"),
        "--from", "2020-13-01",
    )  # fmt: skip
    _one_line_failure(date, 2, "--from must be an ISO date")
    data = _caldec(tmp_path, "bench", "bandit", "--datasets", "mushroomz", "--seeds", "1",
                   "--out", str(tmp_path / "b"))  # fmt: skip
    assert data.returncode == 1 and "Traceback" not in data.stderr
    assert "dataset 'mushroomz' not found" in data.stderr and "--data-dir" in data.stderr
