"""What a store knows ahead of a day's demand, read beside a ``SalesPanel``: promotions, prices and
national holidays.

- Promotions: Kaggle's ``onpromotion`` column of ``train.csv`` (``True``/``False``, empty before
  2014-04-01) or, in files written by ``caldec inventory import``, the share of the day on
  promotion (0..1). Kaggle lists only days with a sale, so a day without a row counts as no
  promotion. A series summed over stores gets the share of its stores on promotion.
- Prices: ``prices.csv`` (``date, store_nbr, item_nbr, price``), written by ``caldec inventory
  import`` when the user's file has prices; Kaggle's files have none (``price`` is ``None``).
- Holidays: ``holidays_events.csv`` rows with ``locale`` National that were not transferred
  (Kaggle's layout; ``caldec inventory synth`` writes it too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from caldec.models.datasets.favorita import CHUNK_ROWS, SalesPanel


@dataclass(frozen=True)
class KnownAhead:
    """``promo`` and ``price`` are ``(days, series)`` like the panel's demand (``price`` ``None``
    when the files have none; ``NaN`` on a day without a price); ``holidays`` the dates."""

    promo: NDArray[np.float64]
    price: NDArray[np.float64] | None
    holidays: frozenset[str]

    def holiday_flags(self, dates: pd.DatetimeIndex) -> NDArray[np.float64]:
        return np.asarray(dates.strftime("%Y-%m-%d").isin(list(self.holidays)), dtype=np.float64)


def _promotion(values: pd.Series) -> NDArray[np.float64]:
    """``True``/``False``/empty or a share in 0..1 as a float (empty: 0)."""
    text = values.astype(str).str.strip().str.lower()
    mapped = text.map({"true": 1.0, "false": 0.0, "nan": 0.0, "none": 0.0, "": 0.0})
    numeric = pd.to_numeric(text.where(mapped.isna()), errors="coerce")
    out = mapped.fillna(numeric).fillna(0.0).to_numpy(dtype=np.float64)
    return np.asarray(np.clip(out, 0.0, 1.0), dtype=np.float64)


def _columns(panel: SalesPanel) -> tuple[dict[int, int], int | None]:
    """``key -> column`` (key ``store * 1e7 + item`` by store, else the item) and, summed over
    stores, ``None`` (the caller divides by the number of stores)."""
    if panel.stores is not None:
        return {
            s * 10_000_000 + i: k
            for k, (s, i) in enumerate(zip(panel.stores, panel.items, strict=True))
        }, None
    return {i: k for k, i in enumerate(panel.items)}, 0


def _spread(
    path: Path, panel: SalesPanel, column: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The sum of ``column`` and the number of rows per panel day and series."""
    keys, summed = _columns(panel)
    total = np.zeros(panel.demand.shape)
    count = np.zeros(panel.demand.shape)
    usecols = ["date", "store_nbr", "item_nbr", column]
    for chunk in pd.read_csv(path, usecols=usecols, chunksize=CHUNK_ROWS, dtype={column: object}):
        rows = panel.dates.get_indexer(pd.to_datetime(chunk["date"]))
        key = chunk["item_nbr"].astype(np.int64)
        if summed is None:
            key = chunk["store_nbr"].astype(np.int64) * 10_000_000 + key
        cols = key.map(keys)
        keep = (rows >= 0) & cols.notna().to_numpy()
        if not keep.any():
            continue
        values = chunk[column][keep]
        numbers = (
            _promotion(values)
            if column == "onpromotion"
            else pd.to_numeric(values, errors="coerce").to_numpy()
        )
        at = (rows[keep], cols[keep].to_numpy().astype(int))
        np.add.at(total, at, np.nan_to_num(numbers))
        np.add.at(count, at, np.isfinite(numbers).astype(np.float64))
    return total, count


def _stores(path: Path) -> int:
    stores: set[int] = set()
    for chunk in pd.read_csv(path, usecols=["store_nbr"], chunksize=CHUNK_ROWS):
        stores.update(int(s) for s in chunk["store_nbr"].unique())
    return max(len(stores), 1)


def load_known_ahead(data_dir: Path, panel: SalesPanel) -> KnownAhead:
    """The promotions, prices and holidays of ``panel``'s series and days."""
    train = data_dir / "train.csv"
    if not train.is_file():
        train = data_dir / "train.csv.gz"
    header = pd.read_csv(train, nrows=0).columns
    promo = np.zeros(panel.demand.shape)
    if "onpromotion" in header:
        total, _ = _spread(train, panel, "onpromotion")
        promo = total if panel.stores is not None else total / _stores(train)
    price = None
    prices = data_dir / "prices.csv"
    if prices.is_file():
        total, count = _spread(prices, panel, "price")
        with np.errstate(invalid="ignore", divide="ignore"):
            price = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    holidays: frozenset[str] = frozenset()
    events = data_dir / "holidays_events.csv"
    if events.is_file():
        table = pd.read_csv(events)
        national = table.get("locale", pd.Series("National", index=table.index)) == "National"
        moved = table.get("transferred", pd.Series(False, index=table.index)).astype(str)
        keep = national & (moved.str.lower() != "true")
        holidays = frozenset(str(d)[:10] for d in table.loc[keep, "date"])
    return KnownAhead(np.clip(promo, 0.0, 1.0), price, holidays)
