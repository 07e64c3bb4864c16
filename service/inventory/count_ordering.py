"""Forecasts of a count-gbm demand model (``models.inventory.count_forecaster``) for an order
request: its negative binomial per day ahead from each item's history and what the request knows
ahead (``promotion``, ``promotion_history``, ``price``), the scenarios the planner plays, and the
forecast logged for the refit."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from caldec.models.events import event_seed
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_features import HISTORY
from caldec.models.inventory.count_forecaster import CountForecaster
from caldec.models.inventory.count_serving import KnownAheadInputs, count_forecast
from caldec.service.core.errors import InvalidInput

if TYPE_CHECKING:
    from caldec.service.inventory.ordering import Entry, Prepared


def _known(entries: Sequence[Entry], horizon: int, days: int) -> KnownAheadInputs:
    """The request's known-ahead values per entry, over the ``days`` before the order's day for
    the histories. No ``promotion_history``: no promotion on any day; a shorter one: none on
    the newest 28 days it leaves out (what the forecast reads), unknown before them (the level
    correction leaves those days out). Prices not sent are unknown."""
    ahead = np.zeros((len(entries), horizon))
    recent = np.zeros((len(entries), days))
    price = np.full((len(entries), horizon), np.nan)
    price_recent = np.full((len(entries), days), np.nan)
    for k, e in enumerate(entries):
        state = e.known
        if state is None:
            continue
        for name, values in (("promotion", state.promotion), ("price", state.price)):
            if values is not None and len(values) != horizon:
                raise InvalidInput(
                    f"item {e.item!r}: {name} must list the {horizon} days ahead, the order's "
                    "day first"
                )
        if state.promotion is not None:
            ahead[k] = state.promotion
        if state.price is not None:
            price[k] = state.price
        if state.promotion_history is not None:
            tail = np.asarray(state.promotion_history[-days:], dtype=np.float64)
            recent[k, : days - max(tail.size, HISTORY)] = np.nan
            recent[k, days - tail.size :] = tail
        if state.price_history:
            past = [np.nan if v is None else v for v in state.price_history[-days:]]
            price_recent[k, days - len(past) :] = past
    return KnownAheadInputs(
        ahead, recent, price if np.isfinite(price).any() else None,
        price_recent if np.isfinite(price_recent).any() else None,
    )  # fmt: skip


def _jsonable(size: np.ndarray[Any, Any]) -> list[float | None]:
    """Sizes for JSON: ``None`` is the Poisson's infinite size."""
    return [float(v) if np.isfinite(v) else None for v in size]


def count_prepared(
    model: CountForecaster,
    entries: Sequence[Entry],
    histories: Sequence[Sequence[float]],
    index: dict[str, int],
    date: dt.date,
    store: str | None,
    calibrated: bool,
    n_samples: int,
) -> list[Prepared]:
    """Every entry's forecast and scenarios; an item the model does not know falls back to the
    heuristic. Each item's scenarios come from a generator its event id seeds (apart from the
    planner's), all items' quantiles in one call per day ahead."""
    from caldec.service.inventory.ordering import Prepared, fill_fallbacks

    horizon = model.config.horizon
    days = HISTORY + model.config.level_window  # what the forecast and its level correction read
    given = _known(entries, horizon, days)  # every item's values are checked, known or not
    known = [k for k, e in enumerate(entries) if e.item in index]
    out: list[Prepared | None] = [None] * len(entries)
    if known:
        series = np.array([index[entries[k].item] for k in known])
        past = np.full((len(known), days), np.nan)  # a shorter history: NaN on the left
        for j, k in enumerate(known):
            tail = np.asarray(histories[k][-days:], dtype=np.float64)
            past[j, days - tail.size :] = tail
        rows = np.array(known)
        prices = given.price_ahead[rows] if given.price_ahead is not None else None
        past_prices = given.price_recent[rows] if given.price_recent is not None else None
        ahead = KnownAheadInputs(
            given.promo_ahead[rows], given.promo_recent[rows], prices, past_prices
        )
        mu, size = count_forecast(model, series, past, pd.Timestamp(date), ahead)
        planned = size if calibrated else np.full(size.shape, nb.POISSON)
        correlation = model.correlation if calibrated else None
        uniforms = np.stack(
            [
                nb.copula_uniforms(
                    n_samples,
                    horizon,
                    np.random.default_rng(event_seed("demand", entries[k].event_id)),
                    correlation,
                )  # fmt: skip
                for k in known
            ]
        )
        recal = list(model.recalibrators) if calibrated else [None] * horizon
        samples = nb.recalibrated_quantiles(uniforms, mu, planned, recal)
        for j, k in enumerate(known):
            mean, std = nb.moments(mu[j], planned[j])
            # logged: the model's negative binomial (the refit's PITs), whichever planner ordered;
            # answered: the distribution this planner planned on (a Poisson's size is null)
            logged = {"family": "negbin", "mean": mu[j].tolist(), "size": _jsonable(size[j])}
            out[k] = Prepared(
                entries[k], mu[j], std, mean, std, recal, None, None, samples[j], logged,
                _jsonable(planned[j]),
            )  # fmt: skip
    by_store = model.stores is not None
    return fill_fallbacks(out, entries, histories, horizon, store if by_store else None)
