"""The ``caldec`` command line: the service's own commands plus the experiments'."""

from __future__ import annotations

from typer.main import get_command
from typer.testing import CliRunner

from caldec.cli.main import app
from caldec.cli.serve import app as service_app

SERVICE_COMMANDS = {"serve", "migrate", "seed", "refit", "keys"}
EXPERIMENT_COMMANDS = {"bench", "replay", "inventory", "mbrl", "data"}
LOG_COMMANDS = {"export", "import", "ope"}  # logs in and out, off-policy evaluation


def _names(typer_app) -> set[str]:  # type: ignore[no-untyped-def]
    return set(get_command(typer_app).commands)  # type: ignore[attr-defined]


def test_caldec_extends_the_service_commands_with_the_experiments() -> None:
    assert _names(service_app) == SERVICE_COMMANDS  # the service knows no experiment
    assert _names(app) == SERVICE_COMMANDS | EXPERIMENT_COMMANDS | LOG_COMMANDS


def test_caldec_version_prints_the_packages_version() -> None:
    from caldec import __version__

    result = CliRunner().invoke(app, ["--version"])
    assert (result.exit_code, result.output) == (0, f"caldec {__version__}\n")


def test_every_command_group_answers_help() -> None:
    runner = CliRunner()
    for name in sorted(_names(app)):
        result = runner.invoke(app, [name, "--help"])
        assert result.exit_code == 0, f"caldec {name} --help: {result.output}"
    groups = {
        "bench": {"bandit", "ope-uci", "ope-obd"},
        "replay": {"bandit", "inventory"},
        "data": {"fetch"},
    }
    for group, subcommands in groups.items():
        command = get_command(app).commands[group]  # type: ignore[attr-defined]
        assert set(command.commands) == subcommands


def test_caldec_refit_of_an_unknown_policy_is_a_one_line_error(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from caldec.service.migrate import upgrade

    url = f"sqlite:///{tmp_path / 'cli.db'}"
    upgrade(url)
    monkeypatch.setenv("CALDEC_DATABASE_URL", url)
    result = CliRunner().invoke(app, ["refit", "--policy", "no-such-policy"])
    assert result.exit_code == 2
    assert "unknown policy 'no-such-policy'" in result.output
    assert "Traceback" not in result.output


def test_a_missing_obd_folder_is_the_usual_one_line_error(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("CALDEC_DATA_DIR", str(tmp_path))
    result = CliRunner().invoke(app, ["bench", "ope-obd", "--data-dir", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.startswith("caldec: error: no obd/ folder with random_all.csv.gz")
    assert result.output.count("\n") == 1


def test_replay_bandit_lists_its_policies_and_refuses_another_in_one_line() -> None:
    from caldec.cli.bandits import REPLAYABLE

    assert {"callinucb-a1", "linucb-a1", "callinucb-holdout"} <= set(REPLAYABLE)
    assert "mabwiser-linucb" not in REPLAYABLE  # not a caldec policy: nothing to replay
    runner = CliRunner()
    shown = " ".join(runner.invoke(app, ["replay", "bandit", "--help"]).output.split())
    assert "callinucb-holdout" in shown.replace("│ ", "").replace(" │", "")
    result = runner.invoke(app, ["replay", "bandit", "--dataset", "synthetic", "--policy", "vw"])
    assert result.exit_code == 2
    assert result.output.startswith("caldec: error: --policy 'vw' cannot be replayed; choose from")
    assert result.output.count("\n") == 1
