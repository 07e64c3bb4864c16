"""The project's outside: the import rule, the Dockerfile, the README, the pins."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from caldec.cli.main import app as cli

ROOT = Path(__file__).resolve().parents[1]


CONTRACTS = (
    "floors: cli > experiments > migrations > service > models",
    "experiments/ drive the models and the HTTP client, never the server's modules",
    "models/ is pure",
    "the service's domains are independent",
    "the service's shared pieces know no domain",
    "models/ domains are independent",
    "models/ shared pieces know no domain",
    "caldec.client is light",
)


def _lint_imports(cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert lint is not None, "import-linter is not installed"
    return subprocess.run([lint, "--no-cache"], cwd=cwd, capture_output=True, text=True, env=env)


def test_the_floors_and_the_domains_hold_in_the_import_graph() -> None:
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    for name in CONTRACTS:
        assert name in result.stdout, name
    assert result.stdout.count("KEPT") == len(CONTRACTS) and "BROKEN" not in result.stdout


@pytest.mark.parametrize(
    ("leak", "code", "contract"),
    [
        ("models/leak.py", "import sqlalchemy\n", "models/ is pure"),
        ("service/leak.py", "import caldec.experiments.bandits.bench\n", "floors"),
        ("experiments/leak.py", "import caldec.cli.main\n", "floors"),
        ("experiments/leak.py", "import caldec.service.bandits.schemas\n", "never the server"),
        (
            "service/inventory/leak.py",
            "import caldec.service.bandits.tables\n",
            "domains are independent",
        ),
        ("service/core/db_leak.py", "", "shared pieces know no domain"),
        (
            "models/inventory/leak.py",
            "import caldec.models.bandits.linucb\n",
            "domains are independent",
        ),
        (
            "caldec/client/leak.py",
            "import caldec.service.core.signatures\n",
            "caldec.client is light",
        ),
    ],
)
def test_the_import_rules_would_catch_a_violation(
    tmp_path: Path, leak: str, code: str, contract: str
) -> None:
    # Run the same contracts over a copy of the tree with one forbidden import added.
    for package in ("caldec", "models", "service", "experiments", "cli", "migrations"):
        shutil.copytree(ROOT / package, tmp_path / package, symlinks=True)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    if leak == "service/core/db_leak.py":  # a shared piece reaching into a domain
        db = tmp_path / "service" / "core" / "db.py"
        db.write_text(
            db.read_text() + "\n\ndef _leak() -> None:\n    import caldec.service.bandits\n"
        )
    else:
        (tmp_path / leak).write_text(code)
    result = _lint_imports(tmp_path, {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert result.returncode != 0 and "BROKEN" in result.stdout
    broken = result.stdout.split("Broken contracts")[-1]
    assert contract in broken, result.stdout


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
    extras = project["optional-dependencies"]
    deps = project["dependencies"] + [d for name, group in extras.items() if name != "all"
                                      for d in group]  # fmt: skip
    unpinned = [d for d in deps if "==" not in d]
    assert unpinned == []
    assert "torch==2.13.0" in extras["inventory"] and "torch==2.13.0" in extras["mbrl"]
    assert not any(
        d.startswith(("torch", "ray", "mujoco", "gymnasium", "numba", "scikit-learn"))
        for d in project["dependencies"]
    ), "the bandit service's core stays light"
    assert extras["all"] == ["caldec[fast,inventory,mbrl,bench]"]


def test_the_package_list_names_every_package_folder() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = config["package-dir"]
    on_disk = {"caldec", "caldec.client"}
    for folder in ("models", "service", "experiments", "migrations", "cli"):
        assert mapped[f"caldec.{folder}"] == folder
        assert (ROOT / "caldec" / folder).resolve() == (ROOT / folder).resolve()
        for path in (ROOT / folder).rglob("*"):  # code and data folders alike (setuptools
            if path.is_file() and "__pycache__" not in path.parts:  # warns of an unlisted one)
                on_disk.add(".".join(("caldec", *path.parent.relative_to(ROOT).parts)))
    assert set(config["packages"]) == on_disk


def test_the_wheel_builds_without_warnings_and_carries_the_data_files(tmp_path: Path) -> None:
    source = tmp_path / "source"  # a copy: the build leaves build/ and *.egg-info beside it
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in ("caldec", "models", "service", "experiments", "migrations", "cli"):
        shutil.copytree(ROOT / name, source / name, symlinks=True, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w",
         str(tmp_path), str(source)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    output = built.stdout + built.stderr
    for warning in ("BuildBackendWarning", "SetuptoolsDeprecationWarning", "would be ignored"):
        assert warning not in output, output
    (wheel,) = tmp_path.glob("caldec-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    data = [
        "caldec/service/dashboard/index.html", "caldec/service/dashboard/app.js",
        "caldec/service/dashboard/favicon.svg", "caldec/migrations/script.py.mako",
        "caldec/migrations/versions/0001_initial.py",
        "caldec/experiments/mbrl/assets/cartpole_swingup.xml",
    ]  # fmt: skip
    assert [name for name in data if name not in names] == []


def test_no_code_imports_the_folders_by_their_old_top_level_names() -> None:
    tracked = subprocess.run(
        ["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    pattern = re.compile(
        r"^\s*(>>> )?(from|import) (models|service|experiments|migrations|cli)\b", re.M
    )
    old = [name for name in tracked if pattern.search((ROOT / name).read_text())]
    assert old == [], f"import these as caldec.<folder>: {old}"


def test_no_module_is_over_400_lines() -> None:
    tracked = subprocess.run(
        ["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    long = {}
    for name in tracked:
        path = ROOT / name
        if path.is_file():
            lines = path.read_text().count("\n")
            if lines > 400:
                long[name] = lines
    assert tracked and long == {}, f"split these modules: {long}"
