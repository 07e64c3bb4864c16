"""``caldec inventory synth|train`` and ``caldec replay inventory`` (Table 2)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from caldec.cli.common import csv_list, error_line

if TYPE_CHECKING:
    from caldec.models.datasets.favorita import Calendar

# the calendar options every inventory command takes (defaults: the paper's)
TRAIN_START = typer.Option("2014-01-01", help="first training day (YYYY-MM-DD)")
TRAIN_END = typer.Option("2016-05-31", help="last training day; its last 20% calibrate")
TEST_START = typer.Option("2016-06-01", help="first test day")
TEST_END = typer.Option("2016-08-31", help="last test day")
DISTRIBUTIONS = ("auto", "negbin", "negbin-constant", "poisson")  # models: count_choice
DISTRIBUTION = typer.Option(
    "auto",
    help="count-gbm: the calibrated scenarios' distribution: negbin (a size per forecast), "
    "negbin-constant (one per day ahead), poisson (the model's own), or auto (the one the "
    "paper's planner earns most with on the newest calibration days)",
)


SCENARIOS = ("auto", "copula", "independent")  # models: count_choice.SCENARIOS
SCENARIOS_OPTION = typer.Option(
    "auto",
    help="count-gbm: the calibrated scenarios' days ahead: copula (drawn jointly with the "
    "measured correlation of the forecast errors), independent, or auto (the one the paper's "
    "planner earns more with on the newest calibration days)",
)


def _one_of(flag: str, value: str, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``, else a one-line error naming ``flag`` (exit 2)."""
    if value not in allowed:
        typer.echo(f"{flag} must be one of {', '.join(allowed)}, not {value!r}", err=True)
        raise typer.Exit(2)
    return value


def _optimizer(value: str, flag: str = "--optimizer") -> str:
    from caldec.models.inventory.planner import OPTIMIZERS

    return _one_of(flag, value, OPTIMIZERS)


def _scenarios(value: str) -> str:
    return _one_of("--scenarios", value, SCENARIOS)


def _distribution(value: str) -> str:
    return _one_of("--distribution", value, DISTRIBUTIONS)


def _calendar(train_start: str, train_end: str, test_start: str, test_end: str) -> Calendar:
    """The calendar of the options, or a one-line error (exit 2)."""
    from caldec.models.datasets.favorita import Calendar
    from caldec.models.errors import ModelInputError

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
    from caldec.models.datasets.favorita_synth import SynthConfig, write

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
    level_window: int = typer.Option(
        28,
        min=0,
        max=28,
        help="count-gbm: days its level correction reads before an order day (0: none)",
    ),
    by: str = typer.Option(
        "item", help="item: one series per item, summed over stores; store: one per store and item"
    ),
    distribution: str = DISTRIBUTION,
    scenarios: str = SCENARIOS_OPTION,
    recipe: str = typer.Option(
        "paper",
        help="paper: the MC-dropout network on the paper's features; count-gbm: LightGBM on "
        "promotions, prices and holidays with a negative binomial (docs/table2/count)",
    ),
    train_start: str = TRAIN_START,
    train_end: str = TRAIN_END,
    test_start: str = TEST_START,
    test_end: str = TEST_END,
) -> None:
    """Train the MC-dropout demand model, recalibrate it, and store a versioned artifact (with
    its calendar: the server refuses orders for days it trained on). With --by store, /order
    forecasts the named store's own series (and requires the store)."""
    from rich.progress import Progress

    from caldec.models.datasets.favorita import load_panel
    from caldec.models.inventory.demand_model import DemandModelConfig
    from caldec.models.inventory.features import n_features
    from caldec.models.inventory.forecaster import save, train_forecaster

    calendar = _calendar(train_start, train_end, test_start, test_end)
    distribution, scenarios = _distribution(distribution), _scenarios(scenarios)
    if by not in ("item", "store"):
        typer.echo(f"--by must be item or store, not {by!r}", err=True)
        raise typer.Exit(2)
    if recipe not in ("paper", "count-gbm"):
        typer.echo(f"--recipe must be paper or count-gbm, not {recipe!r}", err=True)
        raise typer.Exit(2)
    panel = load_panel(data, n_items=items, calendar=calendar, by_store=by == "store")
    if recipe == "count-gbm":
        from caldec.models.datasets.known_ahead import load_known_ahead
        from caldec.models.inventory import count_artifact
        from caldec.models.inventory.count_forecaster import (
            CountModelConfig,
            train_count_forecaster,
        )

        known = load_known_ahead(data, panel)
        config = CountModelConfig(
            seed=seed, level_window=level_window, distribution=distribution, scenarios=scenarios
        )
        count = train_count_forecaster(panel, known, config, calendar)
        path = count_artifact.save(count, out)
        typer.echo(json.dumps({"artifact": str(path), **count.metrics}, indent=2))
        return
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
    planner: str = typer.Option(
        "calibrated,uncalibrated,heuristic",
        help="comma-separated; through the API: calibrated, uncalibrated, heuristic; in process: "
        "oracle (the true demand distribution; needs synthetic --data) and calibrated-refit "
        "(refits its recalibrators every --refit-every days; needs --model)",
    ),
    out: Path = typer.Option(Path("results/inventory")),
    items: int = typer.Option(100, min=1, help="top-selling items (the model must know them)"),
    seeds: int = typer.Option(3, min=1),
    first_seed: int = typer.Option(0, min=0, help="seeds first_seed..first_seed+seeds-1"),
    shelf_life: int = typer.Option(3, min=1, help="days a unit keeps"),
    lead_time: int = typer.Option(1, min=1, help="days until an order is on the shelf"),
    issuing: str = typer.Option("random", help="how the store sells: random or fifo"),
    waste_cost: float = typer.Option(1.0, min=0.0, help="cost of a unit thrown away"),
    stockout_cost: float = typer.Option(1.0, min=0.0, help="cost of a unit of demand missed"),
    case_pack: int = typer.Option(1, min=1, help="orders are whole case packs"),
    min_order: int = typer.Option(0, min=0, help="an order is 0 or at least this"),
    refit_every: int = typer.Option(7, min=1, help="days between calibrated-refit's refits"),
    concurrency: int = typer.Option(2, min=1, help="sales webhooks sent at once"),
    run: str = typer.Option("replay", help="event id prefix (unique per server database)"),
    model: Path | None = typer.Option(None, help="the served artifact (reliability, refit arm)"),
    resume: bool = typer.Option(
        False, help="keep the planner-seed runs already finished in OUT/runs.jsonl"
    ),
    train_start: str = TRAIN_START,
    train_end: str = TRAIN_END,
    test_start: str = TEST_START,
    test_end: str = TEST_END,
) -> None:
    """Walk the test period day by day for every item (one POST /orders a day); Table 2 and
    plots.

    Each planner and seed is written to OUT/runs.jsonl as soon as it finishes; after a failure
    (which names the day and the items) --resume replays only what is missing.
    """
    from rich.console import Console

    from caldec.experiments.inventory.arms import ArmError, check_arms
    from caldec.experiments.inventory.replays import replay_arms, served_recalibrators
    from caldec.experiments.inventory.report import write
    from caldec.experiments.inventory.runlog import ReplayError, RunLog
    from caldec.models.datasets.favorita import load_panel
    from caldec.models.errors import ModelInputError
    from caldec.models.inventory.replenishment import Replenishment

    calendar = _calendar(train_start, train_end, test_start, test_end)
    try:
        rules = Replenishment(
            shelf_life, lead_time, waste_cost, stockout_cost, issuing,  # type: ignore[arg-type]
            case_pack, min_order,
        )  # fmt: skip
    except ModelInputError as exc:
        typer.echo(f"bad replenishment options: {exc}", err=True)
        raise typer.Exit(2) from exc
    arms = csv_list(planner)
    try:
        check_arms(arms, data, model)
    except ArmError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from exc
    from caldec.models.datasets.known_ahead import load_known_ahead

    console = Console()
    panel = load_panel(data, n_items=items, calendar=calendar)
    known = load_known_ahead(data, panel)
    running, runs = False, None
    try:
        runs = RunLog(out / "runs.jsonl", resume=resume)
        runs.check(len(panel.items), asdict(rules), calendar)  # the log is this replay's
        running = True
        rows = replay_arms(
            arms, range(first_seed, first_seed + seeds), runs, panel=panel, rules=rules,
            calendar=calendar, console=console, data=data, url=url, run=run,
            concurrency=concurrency, model=model, refit_every=refit_every,
            known=known,
        )  # fmt: skip
    except (ReplayError, ArmError) as exc:
        typer.echo(error_line(f"replay failed: {exc}"), err=True)
        if running and runs is not None and runs.done:
            typer.echo(
                f"{len(runs.done)} finished run(s) are kept in {runs.path}: rerun with --resume",
                err=True,
            )
        raise typer.Exit(1) from exc
    write(rows, panel, out, console, served_recalibrators(model))
