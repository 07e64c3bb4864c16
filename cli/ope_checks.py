"""``caldec bench ope-uci`` and ``caldec bench ope-obd``: the checks behind docs/ope."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from caldec.cli.common import csv_list, search_dirs


def ope_uci(
    url: str = typer.Option("http://127.0.0.1:8000", help="a running caldec server"),
    datasets: str = typer.Option("shuttle,letter", help="comma-separated UCI sets"),
    horizon: int = typer.Option(20000, min=100, help="logged rounds per set"),
    seed: int = typer.Option(0, min=0),
    resamples: int = typer.Option(300, min=10, help="bootstrap resamples"),
    out: Path = typer.Option(Path("results/ope/uci"), help="output folder"),
    data_dir: list[Path] | None = typer.Option(None, help="extra folders to look in (repeatable)"),
    resume: bool = typer.Option(False, help="keep the sets already in OUT/results.json"),
) -> None:
    """Log a UCI stream with epsilon-greedy CalLinUCB through the API, then estimate other
    policies' values from that log and compare with their true values."""
    from caldec.experiments.bandit.bench import make_task
    from caldec.experiments.bandit.replay import ReplayError
    from caldec.experiments.ope.uci_check import CheckConfig, check_dataset, write
    from caldec.models.datasets.bandit_tables import load_table

    config = CheckConfig(url=url, out=out, seed=seed, resamples=resamples)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    results = json.loads(path.read_text()) if resume and path.exists() else []
    done = {r["dataset"] for r in results}
    for name in csv_list(datasets):
        if name in done:
            continue
        try:
            table = load_table(name, search_dirs(data_dir), None)
            task = make_task(name, table, seed, horizon)
            results.append(check_dataset(task, config))
        except (ReplayError, OSError, ValueError) as exc:
            typer.echo(f"error: {name}: {exc}", err=True)
            raise typer.Exit(1) from exc
        write(results, out)  # after every set: a failure keeps the finished ones
    for done_log in (out / "logs").glob("*"):  # large, and made again by the command
        done_log.unlink()
    if (out / "logs").exists():
        (out / "logs").rmdir()
    typer.echo((out / "results.md").read_text())


def ope_obd(
    data_dir: list[Path] | None = typer.Option(None, help="folders holding obd/ (repeatable)"),
    resamples: int = typer.Option(1000, min=10, help="bootstrap resamples"),
    seed: int = typer.Option(0, min=0),
    out: Path = typer.Option(Path("results/ope/obd"), help="output folder"),
) -> None:
    """The Open Bandit Dataset check: the uniform-random policy's value estimated from the
    Bernoulli-TS log, against the random log's own mean (and Bernoulli TS from the random log)."""
    from caldec.experiments.ope.obd_check import find_obd, run_obd_check, write

    folder = find_obd(search_dirs(data_dir))
    if folder is None:
        typer.echo("error: no obd/ folder with random_all.csv.gz and bts_all.csv.gz found "
                   "(pass --data-dir)", err=True)  # fmt: skip
        raise typer.Exit(1)
    result = run_obd_check(folder, resamples=resamples, seed=seed)
    write(result, out)
    typer.echo((out / "results.md").read_text())
