"""``caldec mbrl``: calibrated PETS on MuJoCo as an offline job (runs, collection, replay)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from caldec.cli.common import csv_list

mbrl_app = typer.Typer(
    help="Calibrated PETS on gymnasium MuJoCo tasks (offline jobs, optionally on Ray).",
    no_args_is_help=True,
)


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


@mbrl_app.command("run")
def mbrl_run(
    env: str = typer.Option(..., help="task id(s), comma-separated, e.g. InvertedPendulum-v5"),
    calibrate: bool | None = typer.Option(
        None, "--calibrate/--no-calibrate", help="one variant; default: both"
    ),
    trials: int | None = typer.Option(None, min=1, help="default: the task's setting"),
    seed: int = typer.Option(0, help="first seed"),
    seeds: int = typer.Option(1, min=1, help="seeds seed, seed+1, ..."),
    out: Path = typer.Option(Path("results/mbrl"), help="output folder (checkpoints, results)"),
    steps_per_trial: int | None = typer.Option(None, min=1),
    horizon: int | None = typer.Option(None, min=1),
    population: int | None = typer.Option(None, min=1),
    elites: int | None = typer.Option(None, min=1),
    iterations: int | None = typer.Option(None, min=1),
    particles: int | None = typer.Option(None, min=1),
    hidden: int | None = typer.Option(None, min=1),
    layers: int | None = typer.Option(None, min=1),
    epochs: int | None = typer.Option(None, min=1, help="training epochs per trial"),
    ensemble_size: int | None = typer.Option(None, min=1),
    propagation: str | None = typer.Option(None, help="ds (default) or ts"),
    recalibrator: str | None = typer.Option(
        None,
        help="the calibrated agent's: sigmoid-logit, sigmoid or isotonic; comma-separated for "
        "one calibrated agent each (default: experiments/mbrl/config.py DEFAULT_RECALIBRATOR)",
    ),
    device: str = typer.Option("cpu", help="cpu, cuda or auto"),
    threads: int = typer.Option(0, min=0, help="torch threads per run (0: torch's default)"),
    ray: bool = typer.Option(False, "--ray", help="one Ray task per run"),
    ray_address: str | None = typer.Option(None, help="a Ray cluster; default: local Ray"),
    cpus_per_run: int = typer.Option(1, min=1, help="Ray CPUs (and torch threads) per run"),
    plots: bool = typer.Option(True),
    progress: bool = typer.Option(True),
) -> None:
    """Run PETS (Algorithm 1) calibrated and/or uncalibrated; resumes from checkpoints."""
    from caldec.experiments.mbrl.config import make_config
    from caldec.experiments.mbrl.report import write_results
    from caldec.experiments.mbrl.scale import run_ray, run_serial
    from caldec.models.errors import ModelInputError

    variants = [True, False] if calibrate is None else [calibrate]
    overrides = {
        "trials": trials,
        "steps_per_trial": steps_per_trial,
        "horizon": horizon,
        "population": population,
        "elites": elites,
        "iterations": iterations,
        "particles": particles,
        "hidden": hidden,
        "layers": layers,
        "epochs": epochs,
        "ensemble_size": ensemble_size,
        "propagation": propagation,
        "device": _device(device),
        "threads": threads,
    }
    kinds: list[str | None] = list(csv_list(recalibrator)) if recalibrator else [None]
    try:
        configs = [
            make_config(task, variant, s, recalibrator=kind, **overrides)
            for task in csv_list(env)
            for s in range(seed, seed + seeds)
            for variant in variants
            for kind in (kinds if variant else kinds[:1])  # one uncalibrated agent
        ]
    except ModelInputError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from exc
    try:
        if ray:
            results = run_ray(configs, out, ray_address, cpus_per_run, progress=progress)
        else:
            results = run_serial(configs, out, progress)
    except ValueError as exc:  # a checkpoint of another run in the way
        typer.echo(str(exc), err=True)
        raise typer.Exit(1) from exc
    for path in write_results(results, out, plots):
        typer.echo(f"wrote {path}")


@mbrl_app.command("collect")
def mbrl_collect(
    env: str = typer.Option(..., help="task id, e.g. InvertedPendulum-v5"),
    out: Path = typer.Option(..., help="the .npz file to write"),
    episodes: int = typer.Option(10, min=1),
    steps: int = typer.Option(200, min=1, help="most steps per episode"),
    seed: int = typer.Option(0),
    policy: str = typer.Option("random", help="random, or checkpoint (a PETS run's agent)"),
    checkpoint: Path | None = typer.Option(None, help="a run folder: OUT/runs/<run id>"),
) -> None:
    """Record transitions (obs, act, next_obs, rew, done, episode) with a policy."""
    from caldec.experiments.mbrl.offline import collect
    from caldec.models.errors import ModelInputError

    try:
        summary = collect(env, out, episodes, steps, seed, policy, checkpoint)
    except ModelInputError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from exc
    typer.echo(json.dumps({k: v for k, v in summary.items() if k != "returns"}, indent=2))


@mbrl_app.command("replay")
def mbrl_replay(
    transitions: Path = typer.Option(..., help="an .npz file from caldec mbrl collect"),
    out: Path = typer.Option(Path("results/mbrl-replay")),
    seed: int = typer.Option(0),
    epochs: int = typer.Option(50, min=1),
    hidden: int = typer.Option(200, min=1),
    layers: int = typer.Option(3, min=1),
    ensemble_size: int = typer.Option(5, min=1),
    propagation: str = typer.Option("ds", help="ds or ts"),
    test_fraction: float = typer.Option(0.2, min=0.01, max=0.9, help="episodes held out"),
    ks: str = typer.Option("1,5,10", help="k-step horizons"),
    plots: bool = typer.Option(True),
) -> None:
    """Fit the ensemble offline, recalibrate it, and score it on held-out episodes."""
    from caldec.experiments.mbrl.offline import replay
    from caldec.models.errors import ModelInputError

    try:
        result = replay(
            transitions,
            out,
            seed=seed,
            epochs=epochs,
            hidden=hidden,
            layers=layers,
            ensemble_size=ensemble_size,
            propagation=propagation,
            test_fraction=test_fraction,
            ks=tuple(int(k) for k in csv_list(ks)),
            plots=plots,
        )
    except (ModelInputError, ValueError) as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from exc
    typer.echo(json.dumps(result["metrics"], indent=2))
