"""The store every inventory arm plays (``models.inventory.store_simulator.Store``) and one
in-process run's record."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

from caldec import __version__
from caldec.models.inventory.store_simulator import Store

__all__ = ["Store", "run_result"]


def run_result(
    planner: str,
    seed: int,
    n_items: int,
    n_days: int,
    store: Store,
    calendar: Any,
    started: float,
    parameters: dict[str, Any],
) -> dict[str, Any]:
    """One in-process run's record: what was played, the store's metrics and trace, the
    rules, the calendar and ``parameters`` (the run's own), its wall time and version."""
    rules = store.rules
    return {
        "planner": planner,
        "seed": seed,
        "items": n_items,
        "days": n_days,
        "metrics": store.metrics(),
        "parameters": {
            "rules": asdict(rules),
            "shelf_life": rules.shelf_life,
            "calendar": asdict(calendar),
            **parameters,
        },
        "wall_seconds": time.perf_counter() - started,
        "version": __version__,
        "trace": store.trace,
    }
