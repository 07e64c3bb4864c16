"""Refitting the demand model's per-day-ahead recalibrators on logged orders and their outcomes.

Calibration points. [ours] An order belongs to the calibration set when its event id hashes
into the calibration fraction (``models.calibration.split.in_calibration_set`` with the split
key ``SPLIT_NAME``); the server marks it when it logs the order. For every calibration order
made on ``day`` and every day ahead ``h``, the point is the PIT ``Phi((y - mu_h) / sigma_h)`` of
the demand ``y`` later logged for the same item and store on ``day + h`` under the raw Gaussian
forecast ``N(mu_h, sigma_h^2)`` logged with the order (the paper's eq. 2 is measured on PIT
values; Kuleshov, Fenner and Ermon, 2018, section 3.1).

Fit and evaluation. A second hash (``in_evaluation_part``) keeps ``eval_fraction`` of the
points out of the fit. A day ahead with at least ``min_points`` fit points and 2 evaluation
points gets a fresh isotonic recalibrator; one with fewer keeps the serving one. The calibration
error (eq. 2) of the raw PIT values, of the serving recalibrators and of the candidates is
measured per day ahead on the evaluation points, and the candidate set is accepted by
``models.calibration.acceptance.accept`` on the mean over the day-aheads measured.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import date, timedelta
from typing import Any

import numpy as np

from caldec.models.calibration.acceptance import accept
from caldec.models.calibration.metrics import calibration_error, gaussian_pit
from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.calibration.split import in_calibration_set, in_evaluation_part
from caldec.models.errors import ModelError
from caldec.models.types import FloatArray

SPLIT_NAME = "inventory"  # the split key of every inventory order's event id


class RefitNotPossible(ModelError):
    """No day ahead has held-out evaluation points with later demand logged."""


@dataclass(frozen=True)
class RefitConfig:
    min_points: int = 20  # fit points a day ahead needs for a fresh recalibrator
    eval_fraction: float = 0.25  # share of the calibration points kept out of the fit
    tolerance: float = 0.0  # [ours] today's rule: accepted when no worse than the serving one


@dataclass(frozen=True)
class LoggedOrder:
    """One logged order joined with its outcome: the raw forecast (``mean``, ``std`` per day
    ahead) made for ``item`` at ``store`` on ``day``, and the demand logged for that day."""

    event_id: str
    item: str
    store: str | None
    day: date
    mean: Sequence[float]
    std: Sequence[float]
    is_calibration: bool
    demand: float


@dataclass(frozen=True)
class RefitOutcome:
    """The candidate recalibrators (the serving one where a day ahead kept it) and the refit's
    metrics: ``per_day_ahead`` errors, the mean ``calibration_error_before`` (serving) and
    ``calibration_error_after`` (candidate), and ``accepted``."""

    accepted: bool
    recalibrators: list[IsotonicRecalibrator | None]
    metrics: dict[str, Any]


def is_calibration_order(event_id: str, fraction: float) -> bool:
    """Whether an order's outcome is kept to calibrate the demand model (not to judge it)."""
    return in_calibration_set(SPLIT_NAME, event_id, fraction)


def pit_points(orders: Sequence[LoggedOrder], horizon: int) -> list[list[tuple[str, float]]]:
    """Per day ahead ``h``, the ``(event_id, PIT)`` of every calibration order whose day
    ``day + h`` has a logged demand for the same item and store (in ``orders``' order).

    Where several orders share an item, store and day, the last one's demand is the day's.

    >>> days = [date(2016, 6, 1), date(2016, 6, 2)]
    >>> orders = [LoggedOrder(f"e{k}", "1", None, d, [2.0, 2.0], [1.0, 1.0], True, 2.0 + k)
    ...           for k, d in enumerate(days)]
    >>> [[(e, round(p, 3)) for e, p in h] for h in pit_points(orders, 2)]
    [[('e0', 0.5), ('e1', 0.841)], [('e0', 0.841)]]
    """
    demand = {(o.item, o.store, o.day): o.demand for o in orders}
    points: list[list[tuple[str, float]]] = [[] for _ in range(horizon)]
    for h in range(horizon):
        ids, mean, std, later = [], [], [], []
        for o in orders:
            if not o.is_calibration:
                continue
            y = demand.get((o.item, o.store, o.day + timedelta(days=h)))
            if y is not None:
                ids.append(o.event_id)
                mean.append(o.mean[h])
                std.append(o.std[h])
                later.append(y)
        if ids:
            pit = gaussian_pit(mean, std, later)
            points[h] = [(e, float(p)) for e, p in zip(ids, pit, strict=True)]
    return points


def split_points(
    points: Sequence[tuple[str, float]], eval_fraction: float
) -> tuple[FloatArray, FloatArray]:
    """``(fit, eval)`` PIT values of one day ahead, split by the hashed evaluation part."""
    evaluate = np.array(
        [in_evaluation_part(SPLIT_NAME, e, eval_fraction) for e, _ in points], dtype=bool
    )
    pit = np.array([p for _, p in points])
    return pit[~evaluate], pit[evaluate]


def _error(recalibrator: IsotonicRecalibrator | None, pit: FloatArray) -> float:
    """Eq. 2 of ``pit`` after ``recalibrator`` (``None``: the raw forecast)."""
    return calibration_error(recalibrator.transform(pit) if recalibrator is not None else pit)


def refit_recalibrators(
    orders: Sequence[LoggedOrder],
    serving: Sequence[IsotonicRecalibrator | None],
    config: RefitConfig = RefitConfig(),
) -> RefitOutcome:
    """Fit candidate per-day-ahead recalibrators on ``orders`` and judge them against
    ``serving`` (one per day ahead, ``None`` for the raw forecast); ``serving`` is not changed.

    Raises ``RefitNotPossible`` when no day ahead has 2 evaluation points.
    """
    horizon = len(serving)
    points = pit_points(orders, horizon)
    candidate = list(serving)
    per_day = []
    for h in range(horizon):
        fit_pit, eval_pit = split_points(points[h], config.eval_fraction)
        if fit_pit.size >= config.min_points and eval_pit.size >= 2:
            candidate[h] = IsotonicRecalibrator().fit(fit_pit)
        if eval_pit.size >= 2:
            per_day.append(
                {
                    "day_ahead": h,
                    "n_fit": int(fit_pit.size),
                    "n_eval": int(eval_pit.size),
                    "raw": _error(None, eval_pit),
                    "serving": _error(serving[h], eval_pit),
                    "candidate": _error(candidate[h], eval_pit),
                }
            )
    if not per_day:
        raise RefitNotPossible("no held-out outcomes with later demand logged yet")
    before = float(np.mean([d["serving"] for d in per_day]))
    after = float(np.mean([d["candidate"] for d in per_day]))
    accepted = accept(after, before, config.tolerance)
    metrics: dict[str, Any] = {
        "per_day_ahead": per_day,
        "calibration_error_before": before,
        "calibration_error_after": after,
        "accepted": accepted,
    }
    return RefitOutcome(accepted, candidate, metrics)
