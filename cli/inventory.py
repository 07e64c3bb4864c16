"""``caldec inventory synth|train`` and ``caldec replay inventory`` (Table 2)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.common import csv_list

if TYPE_CHECKING:
    from models.datasets.favorita import Calendar

# the calendar options every inventory command takes (defaults: the paper's)
TRAIN_START = typer.Option("2014-01-01", help="first training day (YYYY-MM-DD)")
TRAIN_END = typer.Option("2016-05-31", help="last training day; its last 20% calibrate")
TEST_START = typer.Option("2016-06-01", help="first test day")
TEST_END = typer.Option("2016-08-31", help="last test day")


def _calendar(train_start: str, train_end: str, test_start: str, test_end: str) -> Calendar:
    """The calendar of the options, or a one-line error (exit 2)."""
    from models.datasets.favorita import Calendar
    from models.errors import ModelInputError

    try:
        return Calendar(train_start, train_end, test_start, test_end)
    except ModelInputError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from exc


inventory_app = typer.Typer(
    help="Perishable inventory (Table 2) data and models.", no_args_is_help=True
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
    train_start: str = TRAIN_START,
    train_end: str = TRAIN_END,
    test_start: str = TEST_START,
    test_end: str = TEST_END,
) -> None:
    """Train the MC-dropout demand model, recalibrate it, and store a versioned artifact (with
    its calendar: the server refuses orders for days it trained on)."""
    from rich.progress import Progress

    from models.datasets.favorita import load_panel
    from models.inventory.demand_model import DemandModelConfig
    from models.inventory.features import n_features
    from models.inventory.forecaster import save, train_forecaster

    calendar = _calendar(train_start, train_end, test_start, test_end)
    panel = load_panel(data, n_items=items, calendar=calendar)
    config = DemandModelConfig(n_features=n_features(), epochs=epochs, seed=seed)
    with Progress() as progress:
        bar = progress.add_task("training demand model", total=epochs)

        def advance(epoch: int, loss: float) -> None:
            progress.update(bar, advance=1, description=f"epoch {epoch + 1} loss {loss:.4f}")

        forecaster = train_forecaster(panel, config, progress=advance, calendar=calendar)
    path = save(forecaster, out)
    typer.echo(json.dumps({"artifact": str(path), **forecaster.metrics}, indent=2))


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
    resume: bool = typer.Option(
        False, help="keep the planner-seed runs already finished in OUT/runs.jsonl"
    ),
    train_start: str = TRAIN_START,
    train_end: str = TRAIN_END,
    test_start: str = TEST_START,
    test_end: str = TEST_END,
) -> None:
    """Walk the test period day by day for every item through the API; Table 2 and plots.

    Each planner and seed is written to OUT/runs.jsonl as soon as it finishes; after a failure
    (which names the item and day) --resume replays only what is missing.
    """
    from rich.console import Console

    from experiments.inventory.replay import (
        ReplayError,
        RunLog,
        progress_bar,
        replay_planner,
        write,
    )
    from models.datasets.favorita import load_panel

    calendar = _calendar(train_start, train_end, test_start, test_end)
    console = Console()
    panel = load_panel(data, n_items=items, calendar=calendar)
    rows = []
    running = False
    runs = None
    try:
        runs = RunLog(out / "runs.jsonl", resume=resume)
        runs.check(len(panel.items), shelf_life, calendar)
        running = True
        with progress_bar(console) as progress:
            for seed in range(seeds):
                for name in csv_list(planner):
                    if (name, seed) in runs.done:
                        console.print(f"{name} seed {seed}: kept from {runs.path}")
                        rows.append(runs.done[(name, seed)])
                        continue
                    attempt = runs.start(name, seed)
                    row = replay_planner(
                        url,
                        panel,
                        name,
                        seed,
                        shelf_life,
                        run,
                        concurrency,
                        progress,
                        attempt,
                        calendar,
                    )
                    runs.finish(row)
                    rows.append(row)
    except ReplayError as exc:
        typer.echo(f"replay failed: {exc}", err=True)
        if running and runs is not None and runs.done:
            typer.echo(
                f"{len(runs.done)} finished run(s) are kept in {runs.path}: rerun with --resume",
                err=True,
            )
        raise typer.Exit(1) from exc
    recalibrator = None
    if model is not None:
        from models.inventory.forecaster import load

        recalibrator = load(model).model.recalibrators_[0]
    write(rows, panel, out, console, recalibrator)
