"""The service's own commands: ``caldec serve``, ``migrate``, ``seed``, ``refit`` and ``keys``.

The ``caldec`` command line (``cli/main.py``) adds the experiments' commands on top of these.
"""

from __future__ import annotations

import json

import typer
import uvicorn

from caldec.cli.common import database, fail
from caldec.cli.keys import keys_app
from caldec.service.core.settings import Settings

app = typer.Typer(help="caldec: decisions with calibrated uncertainty.", no_args_is_help=True)
app.add_typer(keys_app, name="keys")


@app.command()
def migrate() -> None:
    """Migrate the database at CALDEC_DATABASE_URL to the newest schema."""
    from caldec.service.migrate import upgrade

    settings = Settings()
    upgrade(settings.database_url)
    typer.echo(f"migrated {settings.database_url}")


@app.command()
def seed() -> None:
    """Create the demo policies (demo-linucb, demo-callinucb) if they are missing."""
    from caldec.service.bandits.demo import seed_demo

    with database() as factory:
        created = seed_demo(factory)
    typer.echo(f"demo policies created: {', '.join(created) or 'none (already there)'}")


@app.command()
def serve(
    host: str | None = typer.Option(None, help="default CALDEC_HOST"),
    port: int | None = typer.Option(None, help="default CALDEC_PORT"),
    workers: int = typer.Option(
        1, min=1, max=64, help="worker processes; more than 1 elects one learner among them"
    ),
) -> None:
    """Serve the HTTP API.

    With --workers N > 1 every process decides and logs, one (the holder of the learner lock)
    learns and publishes versions, the others load them (README, "Many workers").
    """
    import os
    import shutil
    import tempfile

    from caldec.service.app import create_app
    from caldec.service.core.connections import uvicorn_options
    from caldec.service.core.coordination import sqlite_file

    settings = Settings()
    _require_schema(settings)
    settings = settings.model_copy(
        update={"host": host or settings.host, "port": port or settings.port}
    )
    options = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "log_config": None,  # uvicorn logs through caldec's handler (service/core/logs.py)
        **uvicorn_options(settings),  # connection cap and header deadline (connections.py)
    }
    if workers == 1:
        uvicorn.run(create_app(settings), **options)
        return
    if settings.database_url.startswith("sqlite") and sqlite_file(settings.database_url) is None:
        typer.echo("--workers needs a database file or PostgreSQL, not in-memory SQLite", err=True)
        raise typer.Exit(2)
    os.environ.update(CALDEC_HOST=settings.host, CALDEC_PORT=str(settings.port))  # the workers'
    made = None
    if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):  # /metrics adds up every worker's counts
        made = tempfile.mkdtemp(prefix="caldec-metrics-")
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = made
    try:
        # each worker process builds its app from the environment, in elected mode
        uvicorn.run(
            "caldec.service.app:create_elected_app", factory=True, workers=workers, **options
        )
    finally:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)


def _require_schema(settings: Settings) -> None:
    """One line and exit 1, before any server starts, when the database cannot be served."""
    from caldec.service.core.db import make_engine
    from caldec.service.migrate import schema_problem

    engine = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
    try:
        problem = schema_problem(engine)
    except Exception as exc:  # noqa: BLE001  (any driver's "cannot connect")
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        problem = f"cannot use the database at {engine.url.render_as_string()}: {first}"
        if engine.dialect.name == "postgresql":
            problem += " (a database must exist before `caldec migrate`: createdb NAME)"
    finally:
        engine.dispose()
    if problem is not None:
        raise fail(problem, 1)


@app.command("refit")
def refit_command(policy: str = typer.Option(..., "--policy", help="policy name")) -> None:
    """Refit a CalLinUCB policy's recalibrator on its logged rewards and store a new version.

    A running server picks the new version up within CALDEC_SYNC_INTERVAL_SECONDS.
    """
    from caldec.service.bandits.refit import refit_named
    from caldec.service.core.errors import NotFound, ServiceError

    with database() as factory:
        try:
            result = refit_named(factory, policy, Settings().max_blob_bytes)
        except NotFound as exc:
            typer.echo(exc.message, err=True)
            raise typer.Exit(2) from exc
        except ServiceError as exc:
            typer.echo(f"refit not possible: {exc.message}", err=True)
            raise typer.Exit(1) from exc
    summary = {"policy": policy, "accepted": result.accepted, "model_version": result.model_version}
    typer.echo(json.dumps({**summary, "metrics": result.metrics}, indent=2))


if __name__ == "__main__":
    app()
