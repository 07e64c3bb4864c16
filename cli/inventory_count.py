"""``caldec inventory import`` (a user's daily or weekly sales file) and ``caldec inventory
compare`` (the count forecaster's like-for-like planners, in process)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from caldec.cli.common import csv_list
from caldec.cli.inventory import (
    DISTRIBUTION,
    SCENARIOS_OPTION,
    TEST_END,
    TEST_START,
    TRAIN_END,
    TRAIN_START,
    _calendar,
    _distribution,
    _optimizer,
    _scenarios,
    inventory_app,
)


@inventory_app.command("import")
def inventory_import(
    csv: Path = typer.Option(..., help="the sales file (.csv or .csv.gz)"),
    out: Path = typer.Option(..., help="folder for train.csv, items.csv, prices.csv, import.json"),
    column: list[str] = typer.Option(
        [],
        help="FIELD=COLUMN, e.g. --column item=brand (fields: date, week, store, item, "
        "units, promotion, price, log_price)",
    ),
    start: str = typer.Option("2000-01-03", help="the first day of week 1 (weekly numbers)"),
    day_weights: str = typer.Option("1,1,1,1,1,1,1", help="weekly units' split, Monday first"),
    seed: int = typer.Option(0, help="seed of the weekly split"),
) -> None:
    """Convert a sales file into the Favorita-shaped files every inventory command reads; weekly
    units are split over their days by a seeded multinomial (see docs/table2/README.md)."""
    import pandas as pd

    from caldec.models.datasets.retail_import import ImportSpec, import_sales, write_files
    from caldec.models.errors import ModelInputError

    mapping = {}
    for pair in column:
        field, sep, name = pair.partition("=")
        if not sep or not field or not name:
            typer.echo(f"--column takes FIELD=COLUMN, got {pair!r}", err=True)
            raise typer.Exit(2)
        mapping[field.strip()] = name.strip()
    try:
        weights = tuple(float(w) for w in csv_list(day_weights))
        spec = ImportSpec(columns=mapping, start=start, day_weights=weights, seed=seed)
        if not csv.is_file():
            raise ModelInputError(f"no such file: {csv}")
        tables = import_sales(pd.read_csv(csv, dtype=str, keep_default_na=False), spec)
    except (ModelInputError, ValueError) as exc:
        typer.echo(f"{csv}: {exc}", err=True)
        raise typer.Exit(2) from exc
    for path in write_files(tables, out):
        typer.echo(f"wrote {path}")
    summary = tables["summary"]
    typer.echo(
        f"{summary['frequency']} file, {summary['rows']} rows, {len(summary['stores'])} store(s) x "
        f"{len(summary['items'])} item(s), {summary['first_day']}..{summary['last_day']}"
    )
    if summary["gaps"]:
        typer.echo(
            f"{len(summary['gaps'])} series miss periods (listed in import.json): their days read "
            "as no sales; choose train and test dates inside the contiguous ones",
            err=True,
        )


@inventory_app.command("compare")
def inventory_compare(
    data: Path = typer.Option(..., help="folder with train.csv (Favorita's or imported)"),
    out: Path = typer.Option(..., help="folder for results.json/.md, forecast.json, compare.png"),
    items: int = typer.Option(100, min=1, help="top-selling items"),
    by: str = typer.Option("store", help="store: one series per store and item; item: summed"),
    seeds: int = typer.Option(5, min=1),
    arms: str = typer.Option(
        "calibrated,calibrated-independent,uncalibrated,heuristic",
        help="calibrated, calibrated-independent, uncalibrated, heuristic; on synthetic files "
        "also oracle, heuristic-true-mean",
    ),
    trees: int = typer.Option(400, min=1),
    seed: int = typer.Option(0, help="the forecaster's seed"),
    level_window: int = typer.Option(
        28,
        min=0,
        max=28,
        help="days the level correction reads before each order day (0: none)",
    ),
    distribution: str = DISTRIBUTION,
    scenarios: str = SCENARIOS_OPTION,
    title: str = typer.Option("Count forecaster, like-for-like planners"),
    resume: bool = typer.Option(False, help="skip the (arm, seed) runs in OUT/runs.jsonl"),
    optimizer: str = typer.Option(
        "combined",
        help="the MPC arms' search: combined (random shooting and the closed-loop rules on the "
        "same scenarios, the better plan; the server's for a count-gbm model), random_shooting "
        "(the paper's), cem or policy (the rules alone)",
    ),
    choice_optimizer: str = typer.Option(
        "random_shooting",
        help="the search the held-out choice of the distribution and the days ahead plays "
        "(random_shooting, the paper's; combined, the server's; cem; policy)",
    ),
    train_start: str = TRAIN_START,
    train_end: str = TRAIN_END,
    test_start: str = TEST_START,
    test_end: str = TEST_END,
) -> None:
    """Train the count forecaster (LightGBM, negative binomial, guarded recalibration, copula
    scenarios), save it under OUT, and play every arm on the test days for each seed."""
    from rich.progress import Progress

    from caldec.experiments.inventory.count_arms import FORECAST_ARMS, TRUTH_ARMS, run_count_arm
    from caldec.experiments.inventory.count_compare import (
        ArmFailed,
        done_runs,
        mean_rewards,
        run_arms,
        write,
    )
    from caldec.models.datasets.favorita import load_panel
    from caldec.models.datasets.favorita_synth import true_demand, written_config
    from caldec.models.datasets.known_ahead import load_known_ahead
    from caldec.models.inventory import count_artifact
    from caldec.models.inventory import count_forecaster as cf
    from caldec.models.inventory.planner import PlannerConfig
    from caldec.models.inventory.replenishment import PAPER_RULES

    calendar = _calendar(train_start, train_end, test_start, test_end)
    distribution, scenarios = _distribution(distribution), _scenarios(scenarios)
    names = csv_list(arms)
    unknown = [a for a in names if a not in FORECAST_ARMS + TRUTH_ARMS]
    synth = written_config(data)
    if unknown or (synth is None and any(a in TRUTH_ARMS for a in names)):
        typer.echo(
            f"unknown arm(s) {', '.join(unknown)}" if unknown
            else f"{', '.join(TRUTH_ARMS)} need synthetic files (no synth.json in {data})",
            err=True,
        )  # fmt: skip
        raise typer.Exit(2)
    if by not in ("store", "item"):
        typer.echo(f"--by must be store or item, not {by!r}", err=True)
        raise typer.Exit(2)
    planner = PlannerConfig(optimizer=_optimizer(optimizer))  # type: ignore[arg-type]
    choice_optimizer = _optimizer(choice_optimizer, "--choice-optimizer")
    out.mkdir(parents=True, exist_ok=True)
    log = out / "runs.jsonl"
    if log.exists() and not resume:
        typer.echo(f"{log} exists: pass --resume to go on, or choose another --out", err=True)
        raise typer.Exit(2)
    panel = load_panel(data, n_items=items, calendar=calendar, by_store=by == "store")
    known = load_known_ahead(data, panel)
    artifacts = sorted(out.glob("demand-v*.npz"))
    if resume and artifacts:
        model = count_artifact.load(artifacts[-1])
        for asked, served in ((distribution, model.config.distribution),
                              (scenarios, model.config.scenarios)):  # fmt: skip
            if asked not in ("auto", served):
                typer.echo(
                    f"{artifacts[-1]} serves {served}, not {asked}: choose another --out",
                    err=True,
                )
                raise typer.Exit(2)
        if model.config.choice_optimizer != choice_optimizer:
            typer.echo(
                f"{artifacts[-1]} chose with {model.config.choice_optimizer}, not "
                f"{choice_optimizer}: choose another --out",
                err=True,
            )
            raise typer.Exit(2)
        typer.echo(f"resuming with {artifacts[-1]}")
    else:
        config = cf.CountModelConfig(
            n_trees=trees, seed=seed, level_window=level_window,
            distribution=distribution, scenarios=scenarios,
            choice_optimizer=choice_optimizer,
        )  # fmt: skip
        model = cf.train_count_forecaster(panel, known, config, calendar)
        typer.echo(f"wrote {count_artifact.save(model, out)}")
    truth = true_demand(synth) if synth is not None else None
    rows = done_runs(log)
    if any(r["parameters"]["planner"].get("optimizer") != optimizer for r in rows):
        typer.echo(f"{log} holds runs of another --optimizer: choose another --out", err=True)
        raise typer.Exit(2)

    def play(arm: str, s: int, progress: Progress) -> dict[str, Any]:
        return run_count_arm(
            arm, s, panel, known, model, PAPER_RULES, calendar, planner,
            truth=truth, progress=progress,
        )  # fmt: skip

    try:
        run_arms(names, seeds, rows, log, play)
    except ArmFailed as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(1) from exc
    for path in write(rows, model.metrics, out, title):
        typer.echo(f"wrote {path}")
    typer.echo(json.dumps(mean_rewards(rows, names)))
