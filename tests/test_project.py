"""The project's outside: the import rule, the Dockerfile, the README, the pins."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

from typer.testing import CliRunner

from cli.main import app as cli

ROOT = Path(__file__).resolve().parents[1]


def test_models_import_nothing_from_the_web_or_database_layers() -> None:
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert lint is not None, "import-linter is not installed"
    result = subprocess.run([lint, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "models/ is pure" in result.stdout and "KEPT" in result.stdout


def test_the_import_rule_would_catch_a_violation(tmp_path: Path) -> None:
    # Run the same contract over a copy of models/ with one forbidden import added.
    shutil.copytree(ROOT / "models", tmp_path / "models")
    shutil.copytree(ROOT / "service", tmp_path / "service")
    (tmp_path / "models" / "leak.py").write_text("import sqlalchemy\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert lint is not None
    result = subprocess.run(
        [lint, "--no-cache"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
    )
    assert result.returncode != 0 and "BROKEN" in result.stdout


def _dockerfile() -> str:
    return (ROOT / "Dockerfile").read_text()


def test_every_file_the_dockerfile_copies_exists() -> None:
    copies = re.findall(r"^COPY\s+(?!--from)(.+)$", _dockerfile(), flags=re.M)
    assert copies
    for line in copies:
        *sources, _dest = line.split()
        for source in sources:
            assert (ROOT / source).exists(), f"Dockerfile copies missing {source}"


def test_every_caldec_command_the_dockerfile_runs_exists() -> None:
    commands = set(re.findall(r"caldec (\w+)", _dockerfile()))
    assert {"migrate", "serve"} <= commands
    for name in commands:
        result = CliRunner().invoke(cli, [name, "--help"])
        assert result.exit_code == 0, f"caldec {name}: {result.output}"
    assert re.search(r"^USER\s+(?!root)\w+", _dockerfile(), flags=re.M), (
        "image must not run as root"
    )
    assert len(re.findall(r"^FROM ", _dockerfile(), flags=re.M)) >= 2, "multi-stage build"


def test_readme_shows_the_two_commands_and_ci_calls_make_test() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "make run" in readme and "make test" in readme
    assert "make test" in (ROOT / ".ci" / "run").read_text()
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^run:", makefile, flags=re.M) and re.search(r"^test:", makefile, flags=re.M)


def test_every_dependency_is_pinned() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["dev"]
    unpinned = [d for d in deps if "==" not in d]
    assert unpinned == []
    assert "torch==2.13.0" in project["dependencies"]
