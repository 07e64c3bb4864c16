"""``caldec bench bandit``: datasets x policies x seeds in process; JSON, Markdown and plots.

[ours] Each run plays the first ``horizon`` rows (default 4000) of the dataset in its seed's
random order, or all rows of a smaller set; the synthetic task has ``horizon`` rounds.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from experiments.bandit import plots, report
from experiments.bandit.caldec_runner import run_caldec
from experiments.bandit.peers import run_peer
from experiments.bandit.policies import (
    ALPHAS,
    BEST_LINUCB,
    PolicySpec,
    resolve,
)
from experiments.bandit.trace import Trace, metrics, regret_curve
from models import __version__
from models.bandit_data import SYNTHETIC, BanditTask, synthetic_linear_task, task_from_table
from models.tabular import LabelledTable, load_table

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


def run_name(dataset: str, policy: str, seed: int) -> str:
    """The policy name a run uses (its split and tie-break hashes depend on it)."""
    safe = "".join(c if c.isalnum() or c in "_.-" else "-" for c in dataset)
    return f"{safe}-{policy}-s{seed}"


def make_task(dataset: str, table: LabelledTable | None, seed: int, horizon: int) -> BanditTask:
    if dataset == SYNTHETIC:
        return synthetic_linear_task(np.random.default_rng(seed), n_rounds=horizon)
    if table is None:
        raise ValueError(f"dataset {dataset!r} was not loaded")
    return task_from_table(table, seed, horizon)


def run_one(
    task: BanditTask, spec: PolicySpec, seed: int, name: str, record_scores: bool = False
) -> Trace:
    if spec.is_caldec:
        return run_caldec(task, spec, seed, name, record_scores=record_scores)
    return run_peer(task, spec, seed)


def run_bench(config: BenchConfig, console: Console | None = None) -> list[dict[str, Any]]:
    console = console or Console()
    specs = resolve(list(config.policies))
    tables: dict[str, LabelledTable | None] = {}
    for dataset in config.datasets:
        tables[dataset] = (
            None if dataset == SYNTHETIC else load_table(dataset, config.search_dirs, config.label)
        )
    results: list[dict[str, Any]] = []
    figure_traces: dict[str, dict[str, Any]] = {}
    total = len(config.datasets) * config.seeds * len(specs)
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task("bandit bench", total=total)
        for dataset, table in tables.items():
            name = table.name if table is not None else SYNTHETIC
            for seed in range(config.seeds):
                task = make_task(dataset, table, seed, config.horizon)
                for spec in specs:
                    progress.update(bar, description=f"{name} seed {seed} {spec.name}")
                    started = time.perf_counter()
                    record = seed == 0 and spec.is_caldec
                    trace = run_one(task, spec, seed, run_name(name, spec.name, seed), record)
                    results.append(
                        {
                            "dataset": name,
                            "policy": spec.name,
                            "seed": seed,
                            "metrics": metrics(task, trace),
                            "regret_curve": regret_curve(task, trace),
                            "parameters": {
                                "horizon": task.n_rounds,
                                "arms": len(task.arms),
                                "features": task.n_features,
                                **spec.params,
                            },
                            "wall_seconds": time.perf_counter() - started,
                            "version": __version__,
                        }
                    )
                    if record:
                        figure_traces.setdefault(name, {})[spec.name] = (task, trace)
                    progress.advance(bar)
    results += best_alpha_rows(results)
    write_outputs(config, results, figure_traces, console)
    return results


def best_alpha_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """LinUCB with the alpha of the grid that has the best mean cumulative reward per dataset
    (chosen in hindsight, on the same runs: an upper bound on tuned LinUCB)."""
    rows = []
    for dataset in sorted({r["dataset"] for r in results}):
        grid = {}
        for alpha in ALPHAS:
            runs = [
                r
                for r in results
                if r["dataset"] == dataset and r["policy"] == f"linucb-a{alpha:g}"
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
                    "policy": BEST_LINUCB,
                    "best_alpha": alpha,
                    "derived_from": f"linucb-a{alpha:g}",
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
    (config.out / "results.md").write_text(report.markdown(results, config))
    written = ["results.json", "results.md"]
    if config.plots:
        written += plots.write_all(results, figure_traces, config.out)
    console.print(f"wrote {', '.join(str(config.out / w) for w in written)}")
