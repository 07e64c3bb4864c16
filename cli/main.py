"""``caldec``: the service's own commands plus the experiments' (bench, replay, inventory, mbrl,
data)."""

from __future__ import annotations

import sys

import typer

from caldec import __version__
from caldec.cli import inventory_count  # noqa: F401  (registers import and compare)
from caldec.cli.bandits import bench_bandit, replay_bandit
from caldec.cli.data import data_app
from caldec.cli.inventory import inventory_app, replay_inventory
from caldec.cli.logs import export_command, import_command, ope_command
from caldec.cli.mbrl import mbrl_app
from caldec.cli.ope_checks import ope_obd, ope_uci
from caldec.cli.serve import app as service_app
from caldec.service.core.settings import Settings

app = typer.Typer(help=service_app.info.help, no_args_is_help=True)
app.registered_commands += service_app.registered_commands
app.registered_groups += service_app.registered_groups


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"caldec {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="print the version, exit"
    ),
) -> None:
    pass


bench_app = typer.Typer(help="Benchmarks run in process.", no_args_is_help=True)
bench_app.command("bandit")(bench_bandit)
bench_app.command("ope-uci")(ope_uci)
bench_app.command("ope-obd")(ope_obd)
replay_app = typer.Typer(help="Replays through the HTTP API.", no_args_is_help=True)
replay_app.command("bandit")(replay_bandit)
replay_app.command("inventory")(replay_inventory)

app.command("export")(export_command)
app.command("import")(import_command)
app.command("ope")(ope_command)
app.add_typer(bench_app, name="bench")
app.add_typer(replay_app, name="replay")
app.add_typer(inventory_app, name="inventory")
app.add_typer(mbrl_app, name="mbrl")
app.add_typer(data_app, name="data")


def main() -> None:
    """The ``caldec`` console script: ``app`` with expected failures as one line
    (``cli/failures.py``; ``--debug`` for the traceback)."""
    from caldec.cli.failures import run

    run(app, sys.argv, lambda: Settings().database_url)


if __name__ == "__main__":
    main()
