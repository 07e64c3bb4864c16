"""The arms of ``caldec replay inventory``: the paper's three through the HTTP API, and two in
process beside them (the oracle, a diagnostic; the refitting calibrated planner)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.progress import Progress

from caldec.experiments.inventory.replay import replay_planner
from caldec.models.datasets.favorita import Calendar, SalesPanel
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.inventory.replenishment import Replenishment

HTTP_ARMS = ("calibrated", "uncalibrated", "heuristic")
IN_PROCESS_ARMS = ("oracle", "calibrated-refit")


class ArmError(RuntimeError):
    """An arm that cannot run with what it was given (said before anything runs)."""


def check_arms(names: list[str], data: Path, model: Path | None) -> None:
    """Refuse, before anything runs, an unknown arm or one that lacks what it needs."""
    from caldec.models.datasets.favorita_synth import written_config

    unknown = [n for n in names if n not in HTTP_ARMS + IN_PROCESS_ARMS]
    if unknown:
        known = ", ".join(HTTP_ARMS + IN_PROCESS_ARMS)
        raise ArmError(f"unknown planner(s) {', '.join(unknown)}; known: {known}")
    if "oracle" in names and written_config(data) is None:
        raise ArmError(
            f"the oracle arm needs the true demand distribution: {data} was not written by "
            "`caldec inventory synth` (no synth.json)"
        )
    if "calibrated-refit" in names and model is None:
        raise ArmError("the calibrated-refit arm needs --model (the artifact to start from)")
    if model is not None and model.with_suffix(".json").is_file():
        meta = json.loads(model.with_suffix(".json").read_text())
        if meta.get("recipe") == "count-gbm" and "calibrated-refit" in names:
            raise ArmError(
                "the calibrated-refit arm replays the paper's MC-dropout model; for a count-gbm "
                "model run `caldec inventory compare` (its calibrated-refit arm), or refit the "
                "server with POST /inventory/refit"
            )
        metrics = meta.get("metrics", {})
        if metrics.get("by") == "store":
            raise ArmError(
                f"{model} forecasts per store (trained with --by store); the replay plays each "
                "item summed over stores: train one with --by item"
            )


def run_arm(
    name: str,
    seed: int,
    attempt: int,
    *,
    panel: SalesPanel,
    data: Path,
    url: str,
    rules: Replenishment,
    run: str,
    concurrency: int,
    calendar: Calendar,
    model: Path | None,
    refit_every: int,
    progress: Progress | None = None,
    known: KnownAhead | None = None,
) -> dict[str, Any]:
    if name in HTTP_ARMS:
        return replay_planner(
            url, panel, name, seed, rules, run, concurrency, progress, attempt, calendar,
            known=known,
        )  # fmt: skip
    if name == "oracle":
        from caldec.experiments.inventory.oracle import oracle_run
        from caldec.models.datasets.favorita_synth import true_demand, written_config

        config = written_config(data)
        if config is None:
            raise ArmError(
                f"the oracle arm needs the true demand distribution: {data} was not written by "
                "`caldec inventory synth` (no synth.json)"
            )
        return oracle_run(panel, true_demand(config), seed, rules, calendar=calendar,
                          progress=progress)  # fmt: skip
    if name == "calibrated-refit":
        from caldec.experiments.inventory.table2 import run_planner
        from caldec.models.inventory.forecaster import load

        if model is None:
            raise ArmError("the calibrated-refit arm needs --model (the artifact to start from)")
        forecaster = load(model)
        return run_planner(
            panel, forecaster, "calibrated", seed, rules=rules, calendar=calendar,
            refit_every=refit_every, progress=progress,
        )  # fmt: skip
    raise ArmError(f"unknown planner {name!r}; known: {', '.join(HTTP_ARMS + IN_PROCESS_ARMS)}")
