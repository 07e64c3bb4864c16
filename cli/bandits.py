"""``caldec bench bandit`` (Table 1 in process) and ``caldec replay bandit`` (through HTTP)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from caldec.cli.common import csv_list, fail, search_dirs
from caldec.experiments.bandits.policies import POLICIES

REPLAYABLE = sorted(name for name, spec in POLICIES.items() if spec.is_caldec)

if TYPE_CHECKING:
    from caldec.experiments.bandits.policies import PolicySpec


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
    from caldec.experiments.bandits.bench import BenchConfig, run_bench
    from caldec.experiments.bandits.policies import DEFAULT_POLICIES

    names = list(DEFAULT_POLICIES) if policies == "all" else csv_list(policies)
    config = BenchConfig(
        datasets=csv_list(datasets),
        policies=names,
        seeds=seeds,
        horizon=horizon,
        out=out,
        search_dirs=search_dirs(data_dir),
        label=label,
        plots=plots,
        jobs=jobs,
        resume=resume,
    )
    run_bench(config)


def exploring(
    spec: PolicySpec, exploration: str | None, epsilon: float | None, temperature: float | None
) -> PolicySpec:
    """The bench policy ``spec`` with another exploration rule (its name says which); checked
    as any policy is, so a bad value is one line before anything is replayed."""
    from dataclasses import replace

    from caldec.models.bandits.policy import PolicyConfig
    from caldec.models.errors import ModelInputError

    given = {"epsilon": epsilon, "temperature": temperature}
    if exploration is None:
        if any(v is not None for v in given.values()):
            raise fail("--epsilon and --temperature go with --exploration")
        return spec
    params = {**spec.params, "exploration": exploration}
    params.update({k: v for k, v in given.items() if v is not None})
    try:
        PolicyConfig(**params)
    except ModelInputError as exc:
        raise fail(str(exc)) from exc
    return replace(spec, name=f"{spec.name}-{exploration}", params=params)


def replay_bandit(
    dataset: str = typer.Option(..., help="dataset name or CSV/parquet path"),
    policy: str = typer.Option(
        "callinucb-a1", help=f"a caldec policy of the bench: {', '.join(REPLAYABLE)}"
    ),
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
    exploration: str | None = typer.Option(
        None,
        help="ucb, epsilon, softmax or thompson instead of the policy's own; an exploring "
        "replay logs propensities that off-policy evaluation can use",
    ),
    epsilon: float | None = typer.Option(None, help="with --exploration epsilon"),
    temperature: float | None = typer.Option(None, help="with --exploration softmax"),
) -> None:
    """Replay a bandit stream through the live API and compare with the in-process run."""
    from caldec.experiments.bandits.bench import make_task, run_name
    from caldec.experiments.bandits.policies import resolve
    from caldec.experiments.bandits.replay import ReplayError, replay
    from caldec.models.datasets.bandit_tables import load_table
    from caldec.models.datasets.bandit_tasks import SYNTHETIC

    if policy not in REPLAYABLE:
        raise fail(f"--policy {policy!r} cannot be replayed; choose from {', '.join(REPLAYABLE)}")
    spec = exploring(resolve([policy])[0], exploration, epsilon, temperature)
    table = None if dataset == SYNTHETIC else load_table(dataset, search_dirs(data_dir), label)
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
        raise fail(f"replay failed: {exc}", 1) from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    m, local = result["metrics"], result["in_process"]
    typer.echo(
        f"{task.name} {spec.name} seed {seed}: {m['rounds']} rounds at "
        f"{m['rounds_per_second']:.0f}/s; cumulative reward {m['cumulative_reward']:.1f} "
        f"(in process {local['cumulative_reward']:.1f}), regret {m['regret']:.1f}; "
        f"same decisions as in process: {result['matches_in_process']}; wrote {out}"
    )
