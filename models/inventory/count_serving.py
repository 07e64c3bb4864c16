"""Serving the count forecaster: the forecast of an order day for some of its series, from the
sales histories and what is known ahead that a request (``POST /order``, ``/orders``) brings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.errors import ModelInputError
from caldec.models.inventory.count_features import HISTORY, SeriesInfo, serving_rows
from caldec.models.inventory.count_forecaster import CountForecaster
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class KnownAheadInputs:
    """Per series: the promotion share of each day ahead ``(S, H)``, of the 28 days before
    ``(S, 28)`` (0: none), and the prices ahead ``(S, H)`` (``NaN``: unknown) or ``None``."""

    promo_ahead: FloatArray
    promo_recent: FloatArray
    price_ahead: FloatArray | None = None


def count_forecast(
    model: CountForecaster,
    series: np.ndarray[Any, Any],
    histories: FloatArray,
    day: pd.Timestamp,
    known: KnownAheadInputs,
) -> tuple[FloatArray, FloatArray]:
    """``(mean, size)`` ``(S, H)`` of the negative binomial per day ahead for ``series``
    (positions in the model's series) ordered on ``day``, ``histories`` ``(S, >= 28)`` their
    daily sales ending the day before."""
    h = model.config.horizon
    n = int(series.size)
    if histories.shape[0] != n or histories.shape[1] < HISTORY:
        raise ModelInputError(f"one history of at least {HISTORY} days per series")
    if known.promo_ahead.shape != (n, h) or known.promo_recent.shape != (n, HISTORY):
        raise ModelInputError(f"promotions must be ({n}, {h}) ahead and ({n}, {HISTORY}) before")
    info = model.info
    subset = SeriesInfo(
        info.scale[series], info.store_code[series], info.item_code[series],
        info.price_ref[series],
    )  # fmt: skip
    x = serving_rows(
        histories, day, known.promo_recent, known.promo_ahead, known.price_ahead,
        model.holidays, subset, h,
    )  # fmt: skip
    return model.forecast(x, np.repeat(series, h))
