"""``caldec bench bandit``: datasets x policies x seeds in process; JSON, Markdown and plots.

[ours] Each run plays the first ``horizon`` rows (default 4000) of the dataset in its seed's
random order, or all rows of a smaller set; the synthetic task has ``horizon`` rounds. Every
policy of a (dataset, seed) sees the same rows, event ids, hash splits and tie-break draws, so
differences are paired per decision. Finished runs are appended to ``OUT/runs.jsonl`` as they
come; ``resume`` skips the runs found there (the seed-0 runs that feed the plots are played
again, since their per-round traces are not kept on disk).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from caldec import __version__
from caldec.experiments.bandits import plots, report
from caldec.experiments.bandits.caldec_runner import run_caldec
from caldec.experiments.bandits.peers import run_peer
from caldec.experiments.bandits.policies import (
    ALPHAS,
    BEST_CALLINUCB,
    BEST_LINUCB,
    PolicySpec,
    resolve,
)
from caldec.experiments.bandits.trace import Trace, metrics, regret_curve
from caldec.models.datasets.bandit_tables import LabelledTable, load_table
from caldec.models.datasets.bandit_tasks import (
    SYNTHETIC,
    BanditTask,
    synthetic_linear_task,
    task_from_table,
)

DEFAULT_DATASETS = (
    "mushroom",
    "shuttle",
    "letter",
    "satimage",
    "adult",
    "digits",
    "wine",
    SYNTHETIC,
)
DEFAULT_HORIZON = 4000
RUNS_FILE = "runs.jsonl"


@dataclass(frozen=True)
class BenchConfig:
    datasets: Sequence[str]
    policies: Sequence[str]
    seeds: int
    horizon: int
    out: Path
    search_dirs: Sequence[Path]
    label: str | None = None
    plots: bool = True
    jobs: int = 1
    resume: bool = False


def run_name(dataset: str, policy: str, seed: int) -> str:
    """The policy name a run uses on a server (unique per dataset, policy and seed)."""
    return f"{safe_name(dataset)}-{policy}-s{seed}"


def event_prefix(dataset: str, seed: int) -> str:
    """The event-id prefix every policy of a (dataset, seed) shares: paired decisions."""
    return f"{safe_name(dataset)}-s{seed}"


def safe_name(dataset: str) -> str:
    return "".join(c if c.isalnum() or c in "_.-" else "-" for c in dataset)


def make_task(dataset: str, table: LabelledTable | None, seed: int, horizon: int) -> BanditTask:
    if dataset == SYNTHETIC:
        return synthetic_linear_task(np.random.default_rng(seed), n_rounds=horizon)
    if table is None:
        raise ValueError(f"dataset {dataset!r} was not loaded")
    return task_from_table(table, seed, horizon)


def run_one(
    task: BanditTask,
    spec: PolicySpec,
    seed: int,
    name: str,
    record_scores: bool = False,
    prefix: str | None = None,
) -> Trace:
    if spec.is_caldec:
        return run_caldec(task, spec, seed, name, record_scores=record_scores, event_prefix=prefix)
    return run_peer(task, spec, seed)


@dataclass(frozen=True)
class _Job:
    dataset: str
    seed: int
    spec: PolicySpec
    record: bool


_TABLES: dict[str, LabelledTable | None] = {}  # per worker process


def _play(job: _Job, config: BenchConfig) -> tuple[dict[str, Any], Any]:
    if job.dataset not in _TABLES:
        _TABLES[job.dataset] = (
            None
            if job.dataset == SYNTHETIC
            else load_table(job.dataset, config.search_dirs, config.label)
        )
    table = _TABLES[job.dataset]
    task = make_task(job.dataset, table, job.seed, config.horizon)
    name = table.name if table is not None else SYNTHETIC
    started = time.perf_counter()
    trace = run_one(
        task,
        job.spec,
        job.seed,
        run_name(name, job.spec.name, job.seed),
        job.record,
        prefix=event_prefix(name, job.seed),
    )
    row = {
        "dataset": name,
        "policy": job.spec.name,
        "seed": job.seed,
        "metrics": metrics(task, trace),
        "regret_curve": regret_curve(task, trace),
        "parameters": {
            "horizon": task.n_rounds,
            "arms": len(task.arms),
            "features": task.n_features,
            **job.spec.params,
        },
        "wall_seconds": time.perf_counter() - started,
        "version": __version__,
    }
    return row, ((task, trace) if job.record else None)


def _play_packed(args: tuple[_Job, BenchConfig]) -> tuple[dict[str, Any], Any]:
    return _play(*args)


def _key(row: dict[str, Any]) -> tuple[str, str, int]:
    return (str(row["dataset"]), str(row["policy"]), int(row["seed"]))


def _done(config: BenchConfig) -> dict[tuple[str, str, int], dict[str, Any]]:
    path = config.out / RUNS_FILE
    if not config.resume or not path.exists():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {_key(r): r for r in rows}


def run_bench(config: BenchConfig, console: Console | None = None) -> list[dict[str, Any]]:
    console = console or Console()
    specs = resolve(list(config.policies))
    config.out.mkdir(parents=True, exist_ok=True)
    done = _done(config)
    if not config.resume:
        (config.out / RUNS_FILE).write_text("")
    # A dataset's name is known before playing only when resuming (to skip the runs on disk);
    # otherwise the worker that loads the table reports it, so no table is read twice.
    names = {d: _dataset_name(d, config) for d in config.datasets} if done else {}
    jobs = [
        _Job(d, seed, spec, record=seed == 0 and spec.is_caldec)
        for d in config.datasets
        for seed in range(config.seeds)
        for spec in specs
        if not done or (names[d], spec.name, seed) not in done or (seed == 0 and spec.is_caldec)
    ]
    results = dict(done)
    figure_traces: dict[str, dict[str, Any]] = {}
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with (
        Progress(*columns, console=console) as progress,
        (config.out / RUNS_FILE).open("a") as runs,
    ):
        # a resumed bench starts its bar at the runs already on disk (kept, not played again)
        replayed = sum(1 for j in jobs if done and (names[j.dataset], j.spec.name, j.seed) in done)
        kept = len(done) - replayed
        bar = progress.add_task(
            f"bandit bench ({len(done)} runs kept)", total=len(jobs) + kept, completed=kept
        )
        for job, (row, recorded) in zip(jobs, _results(jobs, config), strict=True):
            names[job.dataset] = row["dataset"]
            key = _key(row)
            if key not in done:  # a kept run played again for its plot keeps its row
                runs.write(json.dumps(row) + "\n")
                runs.flush()
                results[key] = row
            if recorded is not None:
                figure_traces.setdefault(row["dataset"], {})[row["policy"]] = recorded
            progress.update(bar, description=f"{row['dataset']} seed {row['seed']} {row['policy']}")
            progress.advance(bar)
    order = [(names[d], s.name, seed) for d in config.datasets for seed in range(config.seeds)
             for s in specs]  # fmt: skip
    rows = [results[k] for k in order if k in results]
    rows += best_alpha_rows(rows, "linucb", BEST_LINUCB)
    rows += best_alpha_rows(rows, "callinucb", BEST_CALLINUCB)
    write_outputs(config, rows, figure_traces, console)
    return rows


def _dataset_name(dataset: str, config: BenchConfig) -> str:
    if dataset == SYNTHETIC:
        return SYNTHETIC
    return load_table(dataset, config.search_dirs, config.label).name


def _results(jobs: list[_Job], config: BenchConfig) -> Iterator[tuple[dict[str, Any], Any]]:
    """Each job's row, in job order (``ProcessPoolExecutor.map`` keeps it)."""
    if config.jobs <= 1:
        for job in jobs:
            yield _play(job, config)
        return
    with ProcessPoolExecutor(max_workers=config.jobs) as pool:
        yield from pool.map(_play_packed, [(job, config) for job in jobs], chunksize=1)


def best_alpha_rows(results: list[dict[str, Any]], family: str, label: str) -> list[dict[str, Any]]:
    """``family`` with the alpha of the grid that has the best mean cumulative reward per
    dataset (chosen in hindsight, on the same runs: an upper bound on a tuned alpha)."""
    rows = []
    for dataset in sorted({r["dataset"] for r in results}):
        grid = {}
        for alpha in ALPHAS:
            runs = [
                r
                for r in results
                if r["dataset"] == dataset and r["policy"] == f"{family}-a{alpha:g}"
            ]
            if runs:
                grid[alpha] = (np.mean([r["metrics"]["cumulative_reward"] for r in runs]), runs)
        if not grid:
            continue
        alpha = max(grid, key=lambda a: grid[a][0])
        for run in grid[alpha][1]:
            rows.append(
                {
                    **run,
                    "policy": label,
                    "best_alpha": alpha,
                    "derived_from": f"{family}-a{alpha:g}",
                }
            )
    return rows


def write_outputs(
    config: BenchConfig,
    results: list[dict[str, Any]],
    figure_traces: dict[str, dict[str, Any]],
    console: Console,
) -> None:
    config.out.mkdir(parents=True, exist_ok=True)
    (config.out / "results.json").write_text(json.dumps(results, indent=1))
    written = ["results.json"]
    if config.plots:
        written += plots.write_all(results, figure_traces, config.out)
    (config.out / "results.md").write_text(report.markdown(results, config, written))
    written.insert(1, "results.md")
    console.print(f"wrote {', '.join(str(config.out / w) for w in written)}")
