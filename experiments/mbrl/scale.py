"""Running many PETS runs (tasks x seeds x {calibrated, uncalibrated}) serially or on Ray.

Serially, a rich progress bar counts environment steps. With ``use_ray`` every run is one Ray
task (``num_cpus=cpus_per_run``, one GPU each when the device is CUDA) on a local Ray started
here, or on the cluster at ``address``. Each task writes its checkpoints under ``out/runs``, so
on a cluster ``out`` should be a filesystem every node sees, for resuming; results always come
back to the driver, which writes ``results.json``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from caldec.experiments.mbrl.config import RunConfig
from caldec.experiments.mbrl.pets import run_pets


def _run_one(config: RunConfig, out: str) -> dict[str, Any]:
    return run_pets(config, Path(out))


def _total_steps(configs: list[RunConfig]) -> int:
    return sum(c.trials * c.steps_per_trial for c in configs)


def run_serial(configs: list[RunConfig], out: Path, progress: bool = True) -> list[dict[str, Any]]:
    """Run each config in turn; progress counts trials and environment steps."""
    results: list[dict[str, Any]] = []
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, disable=not progress) as bar:
        overall = bar.add_task("trials", total=sum(c.trials for c in configs))
        for config in configs:
            steps = bar.add_task(
                f"{config.run_id} steps", total=config.trials * config.steps_per_trial
            )

            def on_trial(cfg: RunConfig, record: dict[str, Any], steps_id: Any = steps) -> None:
                bar.advance(overall)
                label = f"{cfg.run_id} trial {record['trial']} return {record['return']:.1f}"
                bar.update(
                    steps_id,
                    description=label,
                    completed=(record["trial"] + 1) * cfg.steps_per_trial,
                )

            results.append(run_pets(config, out, on_trial, on_step=lambda s=steps: bar.advance(s)))
            bar.update(steps, visible=False)
    return results


def run_ray(
    configs: list[RunConfig],
    out: Path,
    address: str | None = None,
    cpus_per_run: int = 1,
    num_cpus: int | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """One Ray task per config; results come back in the order of ``configs``."""
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        gpus = 1 if any(c.device.startswith("cuda") for c in configs) else 0
        remote = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus)(_run_one)
        threaded = [replace(c, threads=c.threads or cpus_per_run) for c in configs]
        refs = [remote.remote(c, str(out.resolve())) for c in threaded]
        index = {ref: k for k, ref in enumerate(refs)}
        results: list[dict[str, Any] | None] = [None] * len(refs)
        pending = list(refs)
        with Progress(disable=not progress) as bar:
            task = bar.add_task("PETS runs on Ray", total=len(refs))
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    results[index[ref]] = ray.get(ref)
                    bar.advance(task)
        return [r for r in results if r is not None]
    finally:
        if started_here:
            ray.shutdown()
