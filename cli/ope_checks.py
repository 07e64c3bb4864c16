"""``caldec bench ope-uci`` and ``caldec bench ope-obd``: the checks behind docs/ope."""

from __future__ import annotations

from pathlib import Path

import typer

from caldec.cli.common import csv_list, fail, search_dirs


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
    from caldec.experiments.ope.uci_check import CheckConfig, CheckFailed, run_checks

    config = CheckConfig(url=url, out=out, seed=seed, resamples=resamples)
    try:
        run_checks(csv_list(datasets), config, search_dirs(data_dir), horizon, resume)
    except CheckFailed as exc:
        raise fail(str(exc), 1) from exc
    typer.echo((out / "results.md").read_text())


def ope_obd(
    data_dir: list[Path] | None = typer.Option(None, help="folders holding obd/ (repeatable)"),
    resamples: int = typer.Option(1000, min=10, help="bootstrap resamples"),
    seed: int = typer.Option(0, min=0),
    out: Path = typer.Option(Path("results/ope/obd"), help="output folder"),
    hybrid: bool = typer.Option(
        True, help="also value hybrid and disjoint candidates on the random log (about 30 s)"
    ),
) -> None:
    """The Open Bandit Dataset check: the uniform-random policy's value estimated from the
    Bernoulli-TS log, against the random log's own mean (and Bernoulli TS from the random log);
    then hybrid candidates (items described by their features) against disjoint ones."""
    from caldec.experiments.ope.obd_check import find_obd, run_obd_check, write

    folder = find_obd(search_dirs(data_dir))
    if folder is None:
        needed = "random_all.csv.gz and bts_all.csv.gz"
        raise fail(f"no obd/ folder with {needed} found (pass --data-dir)", 1)
    result = run_obd_check(folder, resamples=resamples, seed=seed, hybrid=hybrid)
    write(result, out)
    typer.echo((out / "results.md").read_text())
