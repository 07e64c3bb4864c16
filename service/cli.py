"""The ``caldec`` command line."""

from __future__ import annotations

import json
from pathlib import Path

import typer
import uvicorn

from service.cli_keys import keys_app
from service.cli_mbrl import mbrl_app
from service.settings import Settings

app = typer.Typer(help="caldec: decisions with calibrated uncertainty.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks run in process.", no_args_is_help=True)
replay_app = typer.Typer(help="Replays through the HTTP API.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(replay_app, name="replay")
inventory_app = typer.Typer(
    help="Perishable inventory (Table 2) data and models.", no_args_is_help=True
)
app.add_typer(inventory_app, name="inventory")
app.add_typer(mbrl_app, name="mbrl")
app.add_typer(keys_app, name="keys")


def _search_dirs(extra: list[Path] | None) -> list[Path]:
    """``--data-dir`` folders, then ``CALDEC_DATA_DIR``."""
    return [*(extra or []), Settings().data_dir]


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


@app.command()
def migrate() -> None:
    """Migrate the database at CALDEC_DATABASE_URL to the newest schema."""
    from service.migrate import upgrade

    settings = Settings()
    upgrade(settings.database_url)
    typer.echo(f"migrated {settings.database_url}")


@app.command()
def seed() -> None:
    """Create the demo policies (demo-linucb, demo-callinucb) if they are missing."""
    from service.db import make_engine, make_session_factory
    from service.seed import seed_demo

    settings = Settings()
    engine = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
    created = seed_demo(make_session_factory(engine))
    engine.dispose()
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

    from service.app import create_app
    from service.connections import uvicorn_options
    from service.coordination import sqlite_file

    settings = Settings()
    options = {
        "host": host or settings.host,
        "port": port or settings.port,
        "log_level": settings.log_level,
        "log_config": None,  # uvicorn logs through caldec's handler (service/logs.py)
        **uvicorn_options(settings),  # connection cap and header deadline (connections.py)
    }
    if workers == 1:
        uvicorn.run(create_app(settings), **options)  # type: ignore[arg-type]
        return
    if settings.database_url.startswith("sqlite") and sqlite_file(settings.database_url) is None:
        typer.echo("--workers needs a database file or PostgreSQL, not in-memory SQLite", err=True)
        raise typer.Exit(2)
    os.environ["CALDEC_COORDINATION"] = "elected"
    made = None
    if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):  # /metrics adds up every worker's counts
        made = tempfile.mkdtemp(prefix="caldec-metrics-")
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = made
    try:
        uvicorn.run("service.app:create_app", factory=True, workers=workers, **options)  # type: ignore[arg-type]
    finally:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)


@app.command()
def refit(policy: str = typer.Option(..., "--policy", help="policy name")) -> None:
    """Refit a CalLinUCB policy's recalibrator on its logged rewards and store a new version.

    A running server picks the new version up within CALDEC_SYNC_INTERVAL_SECONDS.
    """
    from service.bandits import refit as refit_job
    from service.bandits import repository
    from service.bandits.runtime import load_runtime
    from service.db import make_engine, make_session_factory
    from service.errors import ServiceError

    settings = Settings()
    engine = make_engine(settings.database_url, sqlite_synchronous=settings.sqlite_synchronous)
    factory = make_session_factory(engine)
    try:
        with factory() as session:
            row = repository.policy_by_name(session, policy)
            if row is None:
                typer.echo(f"unknown policy {policy!r}", err=True)
                raise typer.Exit(2)
            runtime = load_runtime(session, row)
        result = refit_job.refit(factory, runtime)
    except ServiceError as exc:
        typer.echo(f"refit not possible: {exc.message}", err=True)
        raise typer.Exit(1) from exc
    finally:
        engine.dispose()
    summary = {"policy": policy, "accepted": result.accepted, "model_version": result.model_version}
    typer.echo(json.dumps({**summary, "metrics": result.metrics}, indent=2))


@bench_app.command("bandit")
def bench_bandit(
    datasets: str = typer.Option(
        "mushroom,shuttle,letter,satimage,adult,digits,wine,synthetic",
        help="comma-separated names or CSV/parquet paths (a 'label' column)",
    ),
    policies: str = typer.Option("all", help="comma-separated policy names, or 'all'"),
    seeds: int = typer.Option(5, min=1),
    horizon: int = typer.Option(4000, min=10, help="rounds per run (fewer if the set is smaller)"),
    out: Path = typer.Option(Path("results/bandit"), help="output folder"),
    data_dir: list[Path] | None = typer.Option(None, help="extra folders to look in (repeatable)"),
    label: str | None = typer.Option(None, help="label column of CSV files without 'label'"),
    plots: bool = typer.Option(True, help="write PNG plots"),
    jobs: int = typer.Option(1, min=1, help="worker processes (runs are independent)"),
    resume: bool = typer.Option(False, help="keep the runs already in OUT/runs.jsonl"),
) -> None:
    """Table 1 in process: datasets x policies x seeds -> results.json, results.md, plots."""
    from experiments.bandit.bench import BenchConfig, run_bench
    from experiments.bandit.policies import DEFAULT_POLICIES

    names = list(DEFAULT_POLICIES) if policies == "all" else _csv(policies)
    config = BenchConfig(
        datasets=_csv(datasets),
        policies=names,
        seeds=seeds,
        horizon=horizon,
        out=out,
        search_dirs=_search_dirs(data_dir),
        label=label,
        plots=plots,
        jobs=jobs,
        resume=resume,
    )
    run_bench(config)


@replay_app.command("bandit")
def replay_bandit(
    dataset: str = typer.Option(..., help="dataset name or CSV/parquet path"),
    policy: str = typer.Option("callinucb-a1", help="a caldec policy of the bench"),
    url: str = typer.Option("http://127.0.0.1:8000"),
    out: Path = typer.Option(Path("results/replay.json")),
    seed: int = typer.Option(0),
    horizon: int = typer.Option(20000, min=10),
    concurrency: int = typer.Option(1, min=1, help="requests in flight (1 keeps the order)"),
    name: str | None = typer.Option(None, help="policy name on the server"),
    event_prefix: str | None = typer.Option(
        None, help="event ids are PREFIX:round (default: the policy name)"
    ),
    data_dir: list[Path] | None = typer.Option(None, help="extra folders to look in (repeatable)"),
    label: str | None = typer.Option(None),
) -> None:
    """Replay a bandit stream through the live API and compare with the in-process run."""
    from experiments.bandit.bench import make_task, run_name
    from experiments.bandit.policies import resolve
    from experiments.bandit.replay import ReplayError, replay
    from models.datasets.bandit_tables import load_table
    from models.datasets.bandit_tasks import SYNTHETIC

    spec = resolve([policy])[0]
    table = None if dataset == SYNTHETIC else load_table(dataset, _search_dirs(data_dir), label)
    task = make_task(dataset, table, seed, horizon)
    try:
        result = replay(
            url,
            task,
            spec,
            seed,
            name or run_name(task.name, spec.name, seed),
            concurrency,
            event_prefix=event_prefix,
        )
    except ReplayError as exc:
        typer.echo(f"replay failed: {exc}", err=True)
        raise typer.Exit(1) from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    m, local = result["metrics"], result["in_process"]
    typer.echo(
        f"{task.name} {spec.name} seed {seed}: {m['rounds']} rounds at "
        f"{m['rounds_per_second']:.0f}/s; cumulative reward {m['cumulative_reward']:.1f} "
        f"(in process {local['cumulative_reward']:.1f}), regret {m['regret']:.1f}; "
        f"same decisions as in process: {result['matches_in_process']}; wrote {out}"
    )


@inventory_app.command("synth")
def inventory_synth(
    out: Path = typer.Option(..., help="folder for train.csv, items.csv, holidays_events.csv"),
    items: int = typer.Option(100, min=1),
    stores: int = typer.Option(5, min=1),
    start: str = typer.Option("2013-01-01"),
    end: str = typer.Option("2017-08-15"),
    seed: int = typer.Option(0),
) -> None:
    """Write seeded, Favorita-shaped sales files (the same loader reads them and Kaggle's)."""
    from models.datasets.favorita_synth import SynthConfig, write

    config = SynthConfig(n_items=items, n_stores=stores, start=start, end=end, seed=seed)
    for path in write(config, out):
        typer.echo(f"wrote {path}")


@inventory_app.command("train")
def inventory_train(
    data: Path = typer.Option(..., help="folder with Favorita train.csv and items.csv"),
    out: Path = typer.Option(Path("artifacts"), help="folder for demand-vN.npz/.json"),
    items: int = typer.Option(100, min=1, help="top-selling items"),
    epochs: int = typer.Option(20, min=1),
    seed: int = typer.Option(0),
) -> None:
    """Train the MC-dropout demand model, recalibrate it, and store a versioned artifact."""
    from rich.progress import Progress

    from models.datasets.favorita import load_favorita
    from models.inventory.demand_model import DemandModelConfig
    from models.inventory.features import n_features
    from models.inventory.forecaster import save, train_forecaster

    panel = load_favorita(data, n_items=items)
    config = DemandModelConfig(n_features=n_features(), epochs=epochs, seed=seed)
    with Progress() as progress:
        bar = progress.add_task("training demand model", total=epochs)

        def advance(epoch: int, loss: float) -> None:
            progress.update(bar, advance=1, description=f"epoch {epoch + 1} loss {loss:.4f}")

        forecaster = train_forecaster(panel, config, progress=advance)
    path = save(forecaster, out)
    typer.echo(json.dumps({"artifact": str(path), **forecaster.metrics}, indent=2))


@replay_app.command("inventory")
def replay_inventory(
    data: Path = typer.Option(..., help="folder with Favorita train.csv and items.csv"),
    url: str = typer.Option("http://127.0.0.1:8000"),
    planner: str = typer.Option("calibrated,uncalibrated,heuristic", help="comma-separated"),
    out: Path = typer.Option(Path("results/inventory")),
    items: int = typer.Option(100, min=1, help="top-selling items (the model must know them)"),
    seeds: int = typer.Option(3, min=1),
    shelf_life: int = typer.Option(3, min=1, help="must match CALDEC_INVENTORY_SHELF_LIFE"),
    concurrency: int = typer.Option(2, min=1, help="items of one day asked at once"),
    run: str = typer.Option("replay", help="event id prefix (unique per server database)"),
    model: Path | None = typer.Option(None, help="the served artifact, for reliability.png"),
) -> None:
    """Walk the test period day by day for every item through the API; Table 2 and plots."""
    from rich.console import Console

    from experiments.inventory.replay import ReplayError, progress_bar, replay_planner, write
    from models.datasets.favorita import load_favorita

    console = Console()
    panel = load_favorita(data, n_items=items)
    rows = []
    try:
        with progress_bar(console) as progress:
            for seed in range(seeds):
                for name in _csv(planner):
                    rows.append(
                        replay_planner(
                            url, panel, name, seed, shelf_life, run, concurrency, progress
                        )
                    )
    except ReplayError as exc:
        typer.echo(f"replay failed: {exc}", err=True)
        raise typer.Exit(1) from exc
    recalibrator = None
    if model is not None:
        from models.inventory.forecaster import load

        recalibrator = load(model).model.recalibrators_[0]
    write(rows, panel, out, console, recalibrator)


if __name__ == "__main__":
    app()
