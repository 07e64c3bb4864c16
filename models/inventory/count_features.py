"""Features of the count forecaster: what is known when an order is planned for day ``t``.

One row per series, order day ``t`` and day ahead ``h`` (the target day ``tau = t + h``), from
sales up to ``t - 1`` and what is known ahead of ``tau``:
- sales (divided by the series' scale): the last 4 days, the 7-, 14- and 28-day means, and the
  mean of the last 4 same weekdays as ``tau``;
- ``tau``'s calendar: day of week, day of month, payday (the 15th or the month's last day), sine
  and cosine of the day of year, national holiday;
- promotion on ``tau`` (a share, 0..1), and the share of the last 28 days on promotion;
- price on ``tau`` relative to the series' reference price (log ratio; missing without prices);
- the day ahead ``h``, the series' log scale, and its store and item (categorical codes).

The same function builds training rows over a whole panel and serving rows for one order day: a
server builds a panel of the last 28 days and the horizon (``serving_rows``), so the two cannot
drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

HISTORY = 28  # days of sales a row needs before its order day
NAMES = (
    "lag1", "lag2", "lag3", "lag4", "mean7", "mean14", "mean28", "same_weekday4",
    "dow", "dom", "payday", "doy_sin", "doy_cos", "holiday",
    "promo", "promo_recent28", "log_price_ratio",
    "day_ahead", "log_scale", "store_code", "item_code",
)  # fmt: skip
CATEGORICAL = ("dow", "store_code", "item_code")


@dataclass(frozen=True)
class SeriesInfo:
    """Per series: its scale, categorical store and item codes and reference price (``NaN``)."""

    scale: FloatArray
    store_code: NDArray[np.int64]
    item_code: NDArray[np.int64]
    price_ref: FloatArray


def rows(
    demand: FloatArray,
    dates: pd.DatetimeIndex,
    promo: FloatArray,
    price: FloatArray | None,
    holiday: FloatArray,
    info: SeriesInfo,
    order_days: NDArray[np.int64],
    horizon: int,
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Features ``(N, F)``, scaled targets ``(N,)`` (``NaN`` past the panel's end), and each
    row's order day, series and day ahead; rows run order day, then series, then day ahead."""
    n_days, n_series = demand.shape
    if promo.shape != demand.shape or (price is not None and price.shape != demand.shape):
        raise ModelInputError("promotions and prices must be (days, series) like the demand")
    if np.any(order_days < HISTORY) or np.any(order_days >= n_days):
        raise ModelInputError(f"an order day needs {HISTORY} days of sales before it")
    scaled = demand / info.scale[None, :]
    t = np.repeat(order_days, n_series * horizon)
    k = np.tile(np.repeat(np.arange(n_series), horizon), order_days.size)
    h = np.tile(np.arange(horizon), order_days.size * n_series)
    tau = t + h
    inside = tau < n_days
    tau_c = np.minimum(tau, n_days - 1)
    cols: list[FloatArray] = [scaled[t - lag, k] for lag in (1, 2, 3, 4)]
    at = np.repeat(np.arange(order_days.size), n_series * horizon)
    cols += [_trailing_mean(scaled, order_days, w)[at, k] for w in (7, 14, 28)]
    cols.append(np.mean([scaled[tau - 7 * j, k] for j in (1, 2, 3, 4)], axis=0))
    day = dates[tau_c] if inside.all() else _extended(dates, tau)
    cols += [
        day.day_of_week.to_numpy(dtype=np.float64),
        day.day.to_numpy(dtype=np.float64),
        ((day.day == 15) | day.is_month_end).astype(np.float64),
        np.sin(2 * np.pi * day.day_of_year.to_numpy() / 365.25),
        np.cos(2 * np.pi * day.day_of_year.to_numpy() / 365.25),
        holiday[tau_c],
        promo[tau_c, k],
        _trailing_mean(promo, order_days, HISTORY)[at, k],
    ]
    if price is None:
        cols.append(np.full(t.size, np.nan))
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            cols.append(np.log(price[tau_c, k] / info.price_ref[k]))
    cols += [
        h.astype(np.float64),
        np.log(info.scale[k]),
        info.store_code[k].astype(np.float64),
        info.item_code[k].astype(np.float64),
    ]
    x = np.column_stack(cols)
    y = np.where(inside, scaled[tau_c, k], np.nan)
    return x, y, t, k, h


def _trailing_mean(values: FloatArray, days: NDArray[np.int64], window: int) -> FloatArray:
    """``(len(days), series)``: the mean of the ``window`` rows before each day, each window
    summed on its own, oldest row first (a running sum's rounding would depend on where the
    panel starts, and a server's panel starts 28 days back; the same order for one series as
    for many, so a one-item request gets the same bits)."""
    acc = np.zeros((days.size, values.shape[1]))
    for j in range(window):
        acc += values[days - window + j]
    return np.asarray(acc / window, dtype=np.float64)


def _extended(dates: pd.DatetimeIndex, tau: NDArray[np.int64]) -> pd.DatetimeIndex:
    return pd.DatetimeIndex(dates[0] + pd.to_timedelta(tau, unit="D"))


def serving_rows(
    histories: FloatArray,
    day: pd.Timestamp,
    promo_recent: FloatArray,
    promo_ahead: FloatArray,
    price_ahead: FloatArray | None,
    holidays: frozenset[str],
    info: SeriesInfo,
    horizon: int,
) -> FloatArray:
    """``(S * horizon, F)`` rows for an order on ``day``: ``histories`` ``(S, >= 28)`` sales
    ending the day before, ``promo_recent`` ``(S, 28)`` and ``promo_ahead``/``price_ahead``
    ``(S, horizon)`` (``NaN`` prices: unknown)."""
    n_series = histories.shape[0]
    if histories.ndim != 2 or histories.shape[1] < HISTORY:
        raise ModelInputError(f"a history needs at least {HISTORY} days of sales")
    dates = pd.date_range(pd.Timestamp(day) - pd.Timedelta(days=HISTORY), periods=HISTORY + horizon)
    demand = np.vstack([histories[:, -HISTORY:].T, np.zeros((horizon, n_series))])
    promo = np.vstack([promo_recent.T, promo_ahead.T])
    price = None
    if price_ahead is not None:
        price = np.vstack([np.full((HISTORY, n_series), np.nan), price_ahead.T])
    holiday = np.asarray(dates.strftime("%Y-%m-%d").isin(list(holidays)), dtype=np.float64)
    x, _, _, _, _ = rows(demand, dates, promo, price, holiday, info, np.array([HISTORY]), horizon)
    return x
