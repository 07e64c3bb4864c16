"""The README's curl session, run as pasted (bash, curl, python3) against a real ``caldec
serve`` on a fresh SQLite database; every ``#   ->`` line under a command is the answer it
must give (``…`` stands for anything)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from caldec.service.migrate import upgrade
from tests.service.test_durability import _free_port, start_server

ROOT = Path(__file__).resolve().parents[2]
MARK = "@@@ command "

pytestmark = pytest.mark.slow


def readme_session() -> list[tuple[str, str | None]]:
    """The curl session's commands, each with its expected answer (None when it shows none)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## A session with curl\n\n```\n", 1)[1].split("```\n", 1)[0]
    steps: list[tuple[str, str | None]] = []
    command: list[str] = []
    for line in block.splitlines():
        if line.startswith("#"):
            body = line.lstrip("#").strip()
            if body.startswith("->"):
                steps[-1] = (steps[-1][0], body[2:].strip())
            else:  # a continued answer
                previous = steps[-1][1]
                assert previous is not None, f"a comment line that is no answer: {line!r}"
                steps[-1] = (steps[-1][0], previous + body)
            continue
        command.append(line)
        if not line.endswith("\\"):
            steps.append(("\n".join(command), None))
            command = []
    assert not command, "the session ends inside a command"
    return steps


def answer_pattern(expected: str) -> re.Pattern[str]:
    """``expected`` as a regular expression in which each ``…`` is anything."""
    return re.compile(".*".join(re.escape(part) for part in expected.split("…")), re.DOTALL)


def test_answer_patterns_match_only_what_they_show() -> None:
    pattern = answer_pattern('{"a":1,…,"c":3}')
    assert pattern.fullmatch('{"a":1,"b":2,"c":3}')
    assert not pattern.fullmatch('{"a":2,"b":2,"c":3}')


@pytest.mark.skipif(shutil.which("curl") is None, reason="the README's session needs curl")
def test_the_readme_curl_session_runs_as_pasted_with_the_answers_it_shows(tmp_path: Path) -> None:
    steps = readme_session()
    assert sum(expected is not None for _, expected in steps) >= 6
    url = f"sqlite:///{tmp_path / 'readme.db'}"
    upgrade(url)
    port = _free_port()
    log = tmp_path / "server.log"
    env = {"CALDEC_DATABASE_URL": url, "CALDEC_PORT": str(port), "CALDEC_HOST": "127.0.0.1",
           "CALDEC_AUTH": "open", "CALDEC_LOG_LEVEL": "info"}  # fmt: skip
    proc = start_server(env, port, log)  # open mode, as make run serves
    try:
        script = "set -euo pipefail\n" + "".join(
            f"{command.replace('localhost:8000', f'127.0.0.1:{port}')}\necho\necho '{MARK}{i}'\n"
            for i, (command, _) in enumerate(steps)
        )
        ran = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert ran.returncode == 0, ran.stderr
    outputs = re.split(rf"{MARK}\d+\n", ran.stdout)[: len(steps)]
    assert len(outputs) == len(steps), ran.stdout
    for (command, expected), output in zip(steps, outputs, strict=True):
        if expected is None:
            assert output.strip() == "", (command, output)
        else:
            assert answer_pattern(expected).fullmatch(output.strip()), (command, expected, output)
    served = log.read_text()
    assert f"the dashboard at http://127.0.0.1:{port}/ui, the API docs at" in served
