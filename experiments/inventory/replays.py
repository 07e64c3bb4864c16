"""``caldec replay inventory``'s loop: every arm and seed in turn, each written to
``runs.jsonl`` as it finishes (``--resume`` keeps those), then Table 2's files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.console import Console

from caldec.experiments.inventory.arms import run_arm
from caldec.experiments.inventory.replay import progress_bar
from caldec.experiments.inventory.runlog import RunLog
from caldec.models.datasets.favorita import Calendar, SalesPanel
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.inventory.replenishment import Replenishment


def replay_arms(
    arms: list[str],
    seeds: range,
    runs: RunLog,
    *,
    panel: SalesPanel,
    rules: Replenishment,
    calendar: Calendar,
    console: Console,
    data: Path,
    url: str,
    run: str,
    concurrency: int,
    model: Path | None,
    refit_every: int,
    known: KnownAhead | None,
) -> list[dict[str, Any]]:
    """Every (arm, seed) not already in ``runs``, in seed order (``run_arm`` plays one); each
    row is written to ``runs`` when it finishes, so a failure (``ReplayError``, ``ArmError``)
    keeps the others."""
    rows = []
    planned = [(name, seed) for seed in seeds for name in arms]
    kept = sum(1 for key in planned if key in runs.done)
    with progress_bar(console) as progress:
        # a resumed replay's overall bar starts at the runs kept on disk
        overall = progress.add_task(
            f"replay ({kept} runs kept)", total=len(planned), completed=kept
        )
        for name, seed in planned:
            if (name, seed) in runs.done:
                console.print(f"{name} seed {seed}: kept from {runs.path}")
                rows.append(runs.done[(name, seed)])
                continue
            attempt = runs.start(name, seed)
            row = run_arm(
                name, seed, attempt, panel=panel, data=data, url=url, rules=rules, run=run,
                concurrency=concurrency, calendar=calendar, model=model,
                refit_every=refit_every, progress=progress, known=known,
            )  # fmt: skip
            runs.finish(row)
            rows.append(row)
            progress.advance(overall)
    return rows


def served_recalibrators(model: Path | None) -> list[Any] | None:
    """The recalibrators of the served artifact (for the reliability plot), or ``None``."""
    if model is None:
        return None
    meta = model.with_suffix(".json")
    if meta.is_file() and json.loads(meta.read_text()).get("recipe") == "count-gbm":
        from caldec.models.inventory import count_artifact

        return list(count_artifact.load(model).recalibrators)
    from caldec.models.inventory.forecaster import load

    return list(load(model).model.recalibrators_)
