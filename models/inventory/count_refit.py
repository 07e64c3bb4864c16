"""Refitting a count-gbm model's recalibrators on the outcomes a server has logged, on a rolling
window, as Algorithm 1 iterates.

[ours] Every logged order of the model's lineage whose ``horizon`` later days all have a logged
demand (same item and store) is a point: the randomized PIT of each day's demand under the
negative binomial logged with the order (seeded by its event id, so a refit is reproducible).
Only the newest ``window_days`` order days are kept, so the recalibrators follow the store. Per
day ahead, an isotonic recalibrator is fit on the older points of the window and served only if
it beats the identity on the newest ``check_fraction`` of the window's days
(``count_guard.guarded_recalibrators``). The new set is accepted when its mean eq. 2 on
those newest days is no worse than the serving set's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import date, timedelta
from typing import Any

import numpy as np

from caldec.models.calibration.metrics import calibration_error
from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.events import event_seed
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_guard import guarded_recalibrators
from caldec.models.inventory.recalibration import RefitNotPossible, RefitOutcome


@dataclass(frozen=True)
class LoggedCount:
    """One logged order of a count-gbm model: its negative binomial per day ahead (``size``
    ``None`` is a Poisson) and the demand logged for its own day."""

    event_id: str
    item: str
    store: str | None
    day: date
    mean: Sequence[float]
    size: Sequence[float | None]
    demand: float


def count_points(
    orders: Sequence[LoggedCount], horizon: int
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Randomized PITs ``(n, horizon)`` of the orders whose every later day has a demand, and
    each one's order day (as days since 1970-01-01)."""
    demand = {(o.item, o.store, o.day): o.demand for o in orders}
    pits, days = [], []
    for o in orders:
        later = [demand.get((o.item, o.store, o.day + timedelta(days=h))) for h in range(horizon)]
        if any(v is None for v in later):
            continue
        size = np.array([np.inf if s is None else s for s in o.size], dtype=np.float64)
        rng = np.random.default_rng(event_seed("pit", o.event_id))
        pits.append(nb.randomized_pit(np.array(later, dtype=np.float64), o.mean, size, rng))
        days.append((o.day - date(1970, 1, 1)).days)
    return np.array(pits).reshape(-1, horizon), np.array(days, dtype=np.int64)


def _error(recal: IsotonicRecalibrator | None, pit: np.ndarray[Any, Any]) -> float:
    return calibration_error(recal.transform(pit) if recal is not None else pit)


MIN_CHECK = 20  # [ours] newest points a day ahead needs before its recalibrator is judged


def refit_count_recalibrators(
    orders: Sequence[LoggedCount],
    serving: Sequence[IsotonicRecalibrator | None],
    window_days: int = 56,
    check_fraction: float = 0.25,
) -> RefitOutcome:
    """Candidate recalibrators from the newest ``window_days`` of ``orders`` and the verdict.

    ``RefitNotPossible`` while the window holds fewer than 4 order days with complete
    outcomes, or fewer than ``MIN_CHECK`` newest points. A day ahead whose candidate could not
    be fit keeps the serving recalibrator; the set is accepted only when it changes something
    and is no worse than the serving one on the newest days."""
    horizon = len(serving)
    pit, days = count_points(orders, horizon)
    if days.size:
        keep = days > days.max() - window_days
        pit, days = pit[keep], days[keep]
    order = np.unique(days)
    if order.size < 4:
        raise RefitNotPossible(
            f"no refit yet: fewer than 4 order days in the last {window_days} whose "
            f"{horizon} days ahead all have sales logged"
        )
    newest = days >= order[min(int(order.size * (1 - check_fraction)), order.size - 1)]
    if newest.sum() < MIN_CHECK or (~newest).sum() < MIN_CHECK:
        raise RefitNotPossible(
            f"no refit yet: {int((~newest).sum())} older and {int(newest.sum())} newest points "
            f"with complete outcomes; each part needs {MIN_CHECK}"
        )
    fresh, report = guarded_recalibrators(pit, days, check_fraction)
    candidate = [
        serving[h] if report[h].get("reason") else fresh[h] for h in range(horizon)
    ]  # too few points to fit: the serving one stays
    per_day = []
    for h in range(horizon):
        check = pit[newest, h]
        per_day.append(
            {
                "day_ahead": h,
                "n_fit": int((~newest).sum()),
                "n_eval": int(newest.sum()),
                "raw": calibration_error(check),
                "serving": _error(serving[h], check),
                "candidate": _error(candidate[h], check),
                "served": candidate[h] is not None,
            }
        )
    before = float(np.mean([d["serving"] for d in per_day]))
    after = float(np.mean([d["candidate"] for d in per_day]))
    changed = any(c is not s for c, s in zip(candidate, serving, strict=True))
    accepted = changed and after <= before
    metrics: dict[str, Any] = {
        "per_day_ahead": per_day,
        "calibration_error_before": before,
        "calibration_error_after": after,
        "accepted": accepted,
        "window_days": window_days,
        "rule": "rolling window; each recalibrator served only if it beats the identity",
    }
    if not changed:
        metrics["reason"] = "nothing to change: every day ahead kept its serving recalibrator"
    return RefitOutcome(accepted, candidate, metrics)
