"""Features and targets of the demand model (paper section 6.2.1, docs/paper-notes.md, section 4).

For item ``i`` on day ``t`` (knowing sales up to and including ``t``): sales of the past 4 days;
7-, 14- and 28-day rolling means; one-hot day of week and week of year; sine and cosine of the
day of year. Targets: sales on each of the next ``horizon`` days. [ours] Sales features and
targets are divided by the item's mean sales on the training days, so one network serves items of
every size; predictions are multiplied back.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

LAGS = 4
WINDOWS = (7, 14, 28)
WARMUP = max(WINDOWS) - 1  # first day with a full 28-day window


def n_features() -> int:
    return LAGS + len(WINDOWS) + 7 + 53 + 2


def calendar_features(dates: pd.DatetimeIndex) -> FloatArray:
    """``(T, 62)``: one-hot day of week, one-hot ISO week, sin and cos of the day of year."""
    dow = np.eye(7)[dates.day_of_week.to_numpy()]
    week = np.eye(53)[dates.isocalendar().week.to_numpy().astype(int) - 1]
    angle = 2 * np.pi * dates.day_of_year.to_numpy() / 365.25
    return np.column_stack([dow, week, np.sin(angle), np.cos(angle)])


def sales_features(scaled: FloatArray) -> FloatArray:
    """``(T, I, 7)``: lags 0..3 and the rolling means, from scaled daily sales ``(T, I)``."""
    t_days, n_items = scaled.shape
    out = np.zeros((t_days, n_items, LAGS + len(WINDOWS)))
    for lag in range(LAGS):
        out[lag:, :, lag] = scaled[: t_days - lag]
    cumulative = np.vstack([np.zeros((1, n_items)), np.cumsum(scaled, axis=0)])
    for k, window in enumerate(WINDOWS):
        end = np.arange(1, t_days + 1)
        start = np.maximum(end - window, 0)
        out[:, :, LAGS + k] = (cumulative[end] - cumulative[start]) / (end - start)[:, None]
    return out


def item_scale(demand: FloatArray) -> FloatArray:
    """Each item's mean daily sales (floored so that never-sold items do not divide by zero)."""
    return np.asarray(np.maximum(demand.mean(axis=0), 1e-3), dtype=np.float64)


def design(
    demand: FloatArray, dates: pd.DatetimeIndex, scale: FloatArray, horizon: int = 5
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Features ``(T, I, F)``, scaled targets ``(T, I, horizon)`` and which days have both."""
    if demand.shape[0] != dates.size or demand.shape[1] != scale.size:
        raise ModelInputError("demand must be (days, items) matching dates and scale")
    scaled = demand / scale[None, :]
    calendar = calendar_features(dates)
    features = np.concatenate(
        [
            sales_features(scaled),
            np.broadcast_to(calendar[:, None, :], (dates.size, scale.size, calendar.shape[1])),
        ],
        axis=2,
    )
    t_days = dates.size
    targets = np.full((t_days, scale.size, horizon), np.nan)
    for h in range(1, horizon + 1):
        targets[: t_days - h, :, h - 1] = scaled[h:]
    valid = np.zeros(t_days, dtype=bool)
    valid[WARMUP : t_days - horizon] = True
    return features, targets, valid


def features_before(history: FloatArray, day: pd.Timestamp, scale: float) -> FloatArray:
    """The feature row an order for ``day`` is planned from: the item's daily sales ``history``
    (oldest first, ending the day before ``day``) and the calendar of that day before."""
    sales = np.asarray(history, dtype=np.float64)
    if sales.ndim != 1 or sales.size < max(WINDOWS):
        raise ModelInputError(f"history needs at least {max(WINDOWS)} days of sales")
    scaled = sales[-max(WINDOWS) :, None] / scale
    last = sales_features(scaled)[-1, 0]
    return np.concatenate([last, _calendar_row(pd.Timestamp(day) - pd.Timedelta(days=1))])


@lru_cache(maxsize=4096)
def _calendar_row(day: pd.Timestamp) -> FloatArray:
    """The calendar features of one day (cached: every item of a store-day shares them)."""
    row: FloatArray = calendar_features(pd.DatetimeIndex([day]))[0]
    row.setflags(write=False)
    return row
