"""[ours] The guard on Algorithm 1's recalibrators: a recalibrator is served only if it beats the
identity (the raw forecast) on the newest days it was not fit on."""

from __future__ import annotations

from typing import Any

import numpy as np

from caldec.models.calibration.metrics import calibration_error
from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray


def newest_days(
    days: np.ndarray[Any, Any], check_fraction: float, who: str
) -> np.ndarray[Any, Any]:
    """The mask of the forecasts made on the newest ``check_fraction`` of their order days
    ``days`` (the guards' check; at least the last day)."""
    order = np.unique(days)
    if order.size < 2:
        raise ModelInputError(f"{who} needs forecasts of at least 2 days")
    return np.asarray(days >= order[min(int(order.size * (1 - check_fraction)), order.size - 1)])


def guarded_recalibrators(
    pit: FloatArray, days: np.ndarray[Any, Any], check_fraction: float
) -> tuple[list[IsotonicRecalibrator | None], list[dict[str, Any]]]:
    """Per day ahead, an isotonic recalibrator fit on the PITs ``(n, H)`` of the older forecasts
    (by order day ``days``), served only if its eq. 2 on the newest ``check_fraction`` of the
    days beats the identity's (``None``: the forecast is served as it is)."""
    newest = newest_days(days, check_fraction, "a guarded recalibrator")
    out: list[IsotonicRecalibrator | None] = []
    report = []
    for h in range(pit.shape[1]):
        older, check = pit[~newest, h], pit[newest, h]
        if older.size < 20 or check.size < 10:
            out.append(None)
            report.append({"day_ahead": h, "served": False, "reason": "too few points"})
            continue
        candidate = IsotonicRecalibrator().fit(older)
        identity = calibration_error(check)
        error = calibration_error(candidate.transform(check))
        out.append(candidate if error < identity else None)
        report.append(
            {"day_ahead": h, "identity": identity, "candidate": error, "served": error < identity}
        )
    return out, report
