"""Load Corporacion Favorita sales (Kaggle's ``train.csv`` and ``items.csv``) as a daily panel.

The paper uses the 100 top-selling items, trains on 2014-01-01..2016-05-31 and tests on
2016-06-01..2016-08-31, with sales standing in for demand (docs/paper-notes.md, section 4). The
Kaggle ``train.csv`` (125 million rows) lists only item-store-days with a sale, so it is read in
chunks and the missing days are filled with zero sales.

[ours] Demand is summed over all stores unless ``store`` is given. Negative ``unit_sales`` are
returns: they are not demand, so a day's demand is the sum of its positive rows, and the returns
are kept beside it. Items are ranked by their positive sales inside the date range.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from caldec.models.datasets.bandit_tables import DatasetUnavailable
from caldec.models.errors import ModelInputError

TRAIN_START, TRAIN_END = "2014-01-01", "2016-05-31"
TEST_START, TEST_END = "2016-06-01", "2016-08-31"
CHUNK_ROWS = 2_000_000


@dataclass(frozen=True)
class Calendar:
    """The training and test ranges of an inventory experiment, inclusive ``YYYY-MM-DD`` dates
    (the paper's by default). ``caldec inventory train`` stores it with the model; ``/order``
    refuses days the model trained on."""

    train_start: str = TRAIN_START
    train_end: str = TRAIN_END
    test_start: str = TEST_START
    test_end: str = TEST_END

    def __post_init__(self) -> None:
        days = []
        for name in ("train_start", "train_end", "test_start", "test_end"):
            value = getattr(self, name)
            try:
                days.append(dt.date.fromisoformat(value))
            except (TypeError, ValueError) as exc:
                raise ModelInputError(f"{name} must be a YYYY-MM-DD date, got {value!r}") from exc
        train_start, train_end, test_start, test_end = days
        if not train_start < train_end < test_start <= test_end:
            raise ModelInputError(
                "the calendar must satisfy train_start < train_end < test_start <= test_end, "
                f"got {self}"
            )

    @property
    def last_training_day(self) -> dt.date:
        return dt.date.fromisoformat(self.train_end)

    def test_days(self, dates: pd.DatetimeIndex) -> NDArray[np.bool_]:
        """Which of ``dates`` fall in the test range."""
        return np.asarray(
            (dates >= pd.Timestamp(self.test_start)) & (dates <= pd.Timestamp(self.test_end))
        )


PAPER = Calendar()


@dataclass(frozen=True)
class SalesPanel:
    """Daily demand of ``items`` (columns) on ``dates`` (rows), and the units returned; with
    ``stores``, column ``k`` is item ``items[k]`` in store ``stores[k]`` (a panel by store)."""

    dates: pd.DatetimeIndex
    items: list[int]
    demand: NDArray[np.float64]
    returns: NDArray[np.float64]
    perishable: NDArray[np.bool_]
    stores: list[int] | None = None

    def between(self, start: str, end: str) -> SalesPanel:
        mask = (self.dates >= pd.Timestamp(start)) & (self.dates <= pd.Timestamp(end))
        return SalesPanel(
            self.dates[mask], self.items, self.demand[mask], self.returns[mask], self.perishable,
            self.stores,
        )  # fmt: skip


def _chunks(path: Path, store: int | None, start: str, end: str) -> Iterator[pd.DataFrame]:
    columns = ["date", "store_nbr", "item_nbr", "unit_sales"]
    for chunk in pd.read_csv(
        path,
        usecols=columns,
        chunksize=CHUNK_ROWS,
        dtype={"store_nbr": "int32", "item_nbr": "int64", "unit_sales": "float64"},
    ):
        chunk = chunk[(chunk["date"] >= start) & (chunk["date"] <= end)]
        if store is not None:
            chunk = chunk[chunk["store_nbr"] == store]
        if not chunk.empty:
            yield chunk


def load_favorita(
    data_dir: Path,
    n_items: int = 100,
    start: str = TRAIN_START,
    end: str = TEST_END,
    store: int | None = None,
    rank_end: str = TRAIN_END,
    by_store: bool = False,
) -> SalesPanel:
    """The ``n_items`` top sellers (ranked on ``start..rank_end``) as a daily panel, summed
    over stores, or (``by_store``) one series per store and top seller, item by item."""
    train, items_file = data_dir / "train.csv", data_dir / "items.csv"
    if not train.is_file():
        gz = data_dir / "train.csv.gz"
        if not gz.is_file():
            raise DatasetUnavailable(
                f"no train.csv in {data_dir}: download the Kaggle 'favorita-grocery-sales-"
                "forecasting' files there, or write synthetic ones with `caldec inventory synth`"
            )
        train = gz
    if n_items < 1:
        raise ModelInputError("n_items must be at least 1")
    top, stores, sold = _top_sellers(train, n_items, start, rank_end, store, by_store)
    # by store: each top item in every store that sold it on the ranking days, item-major
    series = (
        [(s, i) for i in top for s in stores if (s, i) in sold] if stores else [(0, i) for i in top]
    )
    dates = pd.date_range(start, end, freq="D")
    demand, returns = _daily_sales(train, store, (start, end), dates, top, series, bool(stores))
    perishable = np.zeros(len(series), dtype=bool)
    if items_file.is_file():
        info = pd.read_csv(items_file).set_index("item_nbr")
        perishable = np.array([bool(info["perishable"].get(i, 0)) for _, i in series])
    items = [i for _, i in series]
    by = [s for s, _ in series] if stores else None
    return SalesPanel(dates, items, demand, returns, perishable, by)


def _top_sellers(
    train: Path, n_items: int, start: str, rank_end: str, store: int | None, by_store: bool
) -> tuple[list[int], list[int] | None, set[tuple[int, int]]]:
    """The ``n_items`` items that sold most on ``start..rank_end``, the stores seen (by
    store) and the (store, item) pairs that sold on those days."""
    totals: pd.Series = pd.Series(dtype="float64")
    seen_stores: set[int] = set()
    sold: set[tuple[int, int]] = set()
    for chunk in _chunks(train, store, start, rank_end):
        positive = chunk[chunk["unit_sales"] > 0]
        totals = totals.add(positive.groupby("item_nbr")["unit_sales"].sum(), fill_value=0.0)
        seen_stores.update(int(s) for s in chunk["store_nbr"].unique())
        if by_store:
            pairs = zip(
                positive["store_nbr"].astype(int), positive["item_nbr"].astype(int), strict=True
            )
            sold.update(pairs)
    if totals.empty:
        raise ModelInputError(f"no sales between {start} and {rank_end}")
    top = [int(i) for i in totals.sort_values(ascending=False, kind="stable").index[:n_items]]
    return top, sorted(seen_stores) if by_store else None, sold


def _daily_sales(
    train: Path,
    store: int | None,
    days: tuple[str, str],
    dates: pd.DatetimeIndex,
    top: list[int],
    series: list[tuple[int, int]],
    by_store: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Each series' daily units sold and returned ``(days, series)``."""
    item_at = {item: j for j, item in enumerate(top)}
    column = {s * 10_000_000 + i: k for k, (s, i) in enumerate(series)}  # item_nbr < 1e7
    demand = np.zeros((dates.size, len(series)))
    returns = np.zeros((dates.size, len(series)))
    for chunk in _chunks(train, store, *days):
        chunk = chunk[chunk["item_nbr"].isin(top)]
        if chunk.empty:
            continue
        rows = dates.get_indexer(pd.to_datetime(chunk["date"]))
        if by_store:
            key = chunk["store_nbr"].astype(np.int64) * 10_000_000 + chunk["item_nbr"]
            found = key.map(column)
            keep = found.notna().to_numpy()  # a pair that sold nothing on the ranking days
            rows, cols, chunk = rows[keep], found[keep].to_numpy().astype(int), chunk[keep]
        else:
            cols = chunk["item_nbr"].map(item_at).to_numpy()
        sales = chunk["unit_sales"].to_numpy()
        np.add.at(demand, (rows, cols), np.where(sales > 0, sales, 0.0))
        np.add.at(returns, (rows, cols), np.where(sales < 0, -sales, 0.0))
    return demand, returns


def load_panel(
    data_dir: Path, n_items: int = 100, calendar: Calendar = PAPER, by_store: bool = False
) -> SalesPanel:
    """``load_favorita`` over ``calendar``: from the first training day to the last test day,
    the top sellers ranked on the training range (by store when asked)."""
    return load_favorita(
        data_dir,
        n_items=n_items,
        start=calendar.train_start,
        end=calendar.test_end,
        rank_end=calendar.train_end,
        by_store=by_store,
    )
