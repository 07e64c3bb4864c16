"""[ours] The level correction: a series whose forecasts have run high (or low) lately is forecast
that much lower (or higher).

Trees learn how promotions, prices and the calendar move demand in the training years. When a
series' response changes (promotions that lift less, a level that falls), the forecast stays off
for weeks, by the same factor on every day ahead; a store sees it in its own numbers. Before an
order day, the factor of a series is the ratio of its demand to its day-0 forecasts over the
last ``window`` days, shrunk towards 1 by ``prior_days`` days' worth of forecast:

    factor = (sum of demand + prior_days * m) / (sum of forecasts + prior_days * m),

``m`` the mean day-0 forecast of the window, clipped to ``FACTOR_RANGE``. Days whose demand is
unknown (``NaN``) are left out of both sums. A forecast with no bias keeps a factor near 1.
"""

from __future__ import annotations

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.inventory.count_guard import newest_days
from caldec.models.types import FloatArray

FACTOR_RANGE = (0.2, 5.0)


def level_factors(
    forecasts: FloatArray, demand: FloatArray, ends: np.ndarray, window: int, prior_days: float
) -> FloatArray:
    """``(len(ends), n)`` factors: for each ``end``, from rows ``[end - window, end)`` of the
    day-0 ``forecasts`` and ``demand`` ``(T, n)`` (rows: consecutive days; fewer rows before
    the first are used as they are; none gives 1).

    >>> f = np.full((10, 1), 2.0)
    >>> level_factors(f, 0.5 * f, np.array([0, 10]), window=10, prior_days=0.0).ravel().tolist()
    [1.0, 0.5]
    """
    f = np.asarray(forecasts, dtype=np.float64)
    d = np.asarray(demand, dtype=np.float64)
    if f.shape != d.shape or f.ndim != 2:
        raise ModelInputError("forecasts and demand must both be (days, series)")
    if window < 1 or not np.isfinite(prior_days) or prior_days < 0:
        raise ModelInputError("the window must be at least 1 day and the prior non-negative")
    ends = np.asarray(ends, dtype=np.int64)
    if np.any(ends < 0) or np.any(ends > f.shape[0]):
        raise ModelInputError("each end must lie within the rows")
    seen = np.isfinite(d) & np.isfinite(f)
    f, d = np.where(seen, f, 0.0), np.where(seen, d, 0.0)
    n = f.shape[1]
    sum_f, sum_d, count = (np.zeros((ends.size, n)) for _ in range(3))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for j in range(window):  # each window summed on its own, oldest day first
            row = ends - window + j
            inside = (row >= 0)[:, None]
            at = np.maximum(row, 0)
            sum_f += np.where(inside, f[at], 0.0)
            sum_d += np.where(inside, d[at], 0.0)
            count += np.where(inside, seen[at], 0.0)
        prior = prior_days * np.where(count > 0, sum_f / np.maximum(count, 1), 0.0)
        factor = (sum_d + prior) / (sum_f + prior)
    factor = np.where(np.isfinite(factor) & (count > 0) & (sum_f + prior > 0), factor, 1.0)
    return np.asarray(np.clip(factor, *FACTOR_RANGE), dtype=np.float64)


def level_check(
    raw: FloatArray,
    corrected: FloatArray,
    target: FloatArray,
    days: np.ndarray,
    check_fraction: float,
) -> dict[str, float | bool]:
    """[ours] The guard on the correction, like the recalibrators': served only if it lowers the
    mean absolute error of the forecast means ``(n, H)`` on the newest ``check_fraction`` of the
    calibration days (``days``: each forecast's order day). Where a forecast is not biased, as on
    slow series whose 28-day sums are a few units, the factor is mostly noise."""
    newest = newest_days(days, check_fraction, "the level check")
    seen = np.isfinite(target[newest])
    without = float(np.mean(np.abs(raw[newest] - target[newest])[seen]))
    with_it = float(np.mean(np.abs(corrected[newest] - target[newest])[seen]))
    return {"mae_without": without, "mae_with": with_it, "served": with_it < without}
