"""Serving the count forecaster: the forecast of an order day for some of its series, from the
sales histories and what is known ahead that a request (``POST /order``, ``/orders``) brings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.errors import ModelInputError
from caldec.models.inventory.count_features import HISTORY, SeriesInfo, rows, serving_rows
from caldec.models.inventory.count_forecaster import CountForecaster
from caldec.models.inventory.count_level import level_factors
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class KnownAheadInputs:
    """Per series: the promotion share of each day ahead ``(S, H)``, of the days before
    ``(S, >= 28)``, the newest last (0: none; ``NaN``: not sent, read only by the level
    correction), the prices ahead ``(S, H)`` and of the days before ``(S, days)`` (``NaN``:
    unknown), each or ``None``."""

    promo_ahead: FloatArray
    promo_recent: FloatArray
    price_ahead: FloatArray | None = None
    price_recent: FloatArray | None = None


def count_forecast(
    model: CountForecaster,
    series: np.ndarray[Any, Any],
    histories: FloatArray,
    day: pd.Timestamp,
    known: KnownAheadInputs,
) -> tuple[FloatArray, FloatArray]:
    """``(mean, size)`` ``(S, H)`` of the negative binomial per day ahead for ``series``
    (positions in the model's series) ordered on ``day``, ``histories`` ``(S, >= 28)`` their
    daily sales ending the day before (``NaN`` on the left: a shorter history). With a level
    window, each series' level correction is read from its days before the newest 28, as far
    as its history reaches (``served_level``)."""
    h = model.config.horizon
    n = int(series.size)
    if histories.shape[0] != n or histories.shape[1] < HISTORY:
        raise ModelInputError(f"one history of at least {HISTORY} days per series")
    if not np.all(np.isfinite(histories[:, -HISTORY:])):
        raise ModelInputError(f"the newest {HISTORY} days of every history must be known")
    if not np.all(np.isfinite(known.promo_recent[:, -HISTORY:])):
        raise ModelInputError(f"the newest {HISTORY} days of promotions must be known (0: none)")
    if known.promo_ahead.shape != (n, h) or known.promo_recent.ndim != 2:
        raise ModelInputError(f"promotions must be ({n}, {h}) ahead and ({n}, days) before")
    if known.promo_recent.shape[0] != n or known.promo_recent.shape[1] < HISTORY:
        raise ModelInputError(f"promotions before must cover at least {HISTORY} days")
    subset = _subset(model, series)
    x = serving_rows(
        histories, day, known.promo_recent[:, -HISTORY:], known.promo_ahead, known.price_ahead,
        model.holidays, subset, h,
    )  # fmt: skip
    return model.forecast(
        x, np.repeat(series, h), served_level(model, series, histories, day, known)
    )


def _aligned(values: FloatArray, n: int, span: int, missing: float) -> FloatArray:
    """The newest ``span`` columns of ``values`` ``(n, any)``, ``missing`` on the left."""
    out = np.full((n, span), missing)
    tail = values[:, -span:]
    out[:, span - tail.shape[1] :] = tail
    return out


def _subset(model: CountForecaster, series: np.ndarray[Any, Any]) -> SeriesInfo:
    info = model.info
    return SeriesInfo(
        info.scale[series], info.store_code[series], info.item_code[series],
        info.price_ref[series],
    )  # fmt: skip


def served_level(
    model: CountForecaster,
    series: np.ndarray[Any, Any],
    histories: FloatArray,
    day: pd.Timestamp,
    known: KnownAheadInputs,
) -> FloatArray:
    """``(S,)``: each series' level correction (``count_level``) on ``day``: its sales on the
    up to ``level_window`` days before ``day`` against its day-0 forecasts of them, each made
    from the 28 days before it, as far as ``histories`` reach. Those forecasts read the
    promotions and prices of ``known.promo_recent`` and ``known.price_recent``; a day whose
    promotions are not known (``NaN``) is left out, an unknown price is forecast without one."""
    window, n = model.config.level_window, int(series.size)
    days = min(window, histories.shape[1] - HISTORY)
    if window == 0 or days <= 0:
        return np.ones(n)
    span = HISTORY + days
    sales = histories[:, -span:]
    real = np.isfinite(sales)
    promo = _aligned(known.promo_recent, n, span, 0.0)
    price = None
    if known.price_recent is not None and np.isfinite(known.price_recent).any():
        price = np.vstack(
            [_aligned(known.price_recent, n, span, np.nan).T, np.full((1, n), np.nan)]
        )
    real = real & np.isfinite(promo)
    promo = np.nan_to_num(promo)
    dates = pd.date_range(pd.Timestamp(day) - pd.Timedelta(days=span), periods=span + 1)
    holiday = np.asarray(dates.strftime("%Y-%m-%d").isin(list(model.holidays)), dtype=np.float64)
    x, _, _, k, _ = rows(  # day-0 rows only
        np.vstack([np.nan_to_num(sales).T, np.zeros((1, n))]), dates,
        np.vstack([promo.T, np.zeros((1, n))]), price, holiday, _subset(model, series),
        np.arange(HISTORY, span), 1,
    )  # fmt: skip
    day0 = model.mean(x, series[k]).reshape(days, n)
    whole = np.stack([real[:, j : j + HISTORY + 1].all(axis=1) for j in range(days)])
    day0 = np.where(whole, day0, np.nan)
    factors = level_factors(
        day0, sales[:, HISTORY:].T, np.array([days]), window, model.config.level_prior_days
    )
    return np.asarray(factors[0], dtype=np.float64)
