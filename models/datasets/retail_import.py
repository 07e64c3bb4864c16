"""A user's own sales file (daily or weekly) into the Favorita-shaped files the loader reads.

The input is one CSV with a row per store, item and period: ``date`` (daily, ``YYYY-MM-DD``) or
``week`` (a week number, week 1 starting on ``start``, or the week's first day as a date),
``store`` and ``item`` (any labels; either may be missing for a single store or item),
``units``, and optionally ``promotion`` (the share of the period on promotion, 0..1, or
true/false) and ``price`` (or ``log_price``). ``columns`` maps these names to the file's own.

Output (``write_files``): ``train.csv`` (Kaggle's columns; ``onpromotion`` holds the share),
``items.csv``, ``prices.csv`` when there are prices, and ``import.json``: the labels behind the
store and item numbers, the periods missing inside each series, and the split's seed.

Weekly units are spread over the week's days [ours]: ``units`` is rounded to whole units and
drawn as a multinomial over the 7 days with probabilities ``day_weights`` (Monday first; uniform
by default), from a generator seeded with ``seed``, series by series in sorted order, so one seed
gives the same files. The promotion share and the price apply to every day of their week.
A week missing inside a series is left out (its days read as zero sales): choose train and test
dates inside a series' contiguous weeks (``import.json`` lists the gaps).
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.errors import ModelInputError

FIELDS = ("date", "week", "store", "item", "units", "promotion", "price", "log_price")
IMPORT_FILE = "import.json"


@dataclass(frozen=True)
class ImportSpec:
    columns: Mapping[str, str] = field(default_factory=dict)  # our field -> the file's column
    start: str = "2000-01-03"  # the first day of week 1 (a Monday by default)
    day_weights: Sequence[float] = (1, 1, 1, 1, 1, 1, 1)  # Monday .. Sunday
    seed: int = 0
    perishable: bool = True

    def column(self, name: str) -> str:
        return self.columns.get(name, name)


def _check_spec(spec: ImportSpec) -> None:
    unknown = sorted(set(spec.columns) - set(FIELDS))
    if unknown:
        raise ModelInputError(f"unknown field(s) {', '.join(unknown)}; known: {', '.join(FIELDS)}")
    weights = np.asarray(spec.day_weights, dtype=np.float64)
    if weights.shape != (7,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ModelInputError("day_weights must be 7 non-negative numbers, Monday first")
    if weights.sum() <= 0:
        raise ModelInputError("day_weights must not all be 0")
    try:
        dt.date.fromisoformat(spec.start)
    except ValueError as exc:
        raise ModelInputError(f"start must be a YYYY-MM-DD date, got {spec.start!r}") from exc


def _labels(frame: pd.DataFrame, spec: ImportSpec, name: str) -> pd.Series:
    column = spec.column(name)
    if column not in frame:
        return pd.Series("1", index=frame.index)  # one store or one item
    values = frame[column].astype(str).str.strip()
    bad = values.str.contains(r"[\x00-\x1f]", regex=True) | (values == "") | frame[column].isna()
    if bad.any():
        row = int(np.flatnonzero(bad.to_numpy())[0]) + 2
        raise ModelInputError(f"line {row}: {column!r} is empty or holds control characters")
    return values


def _numbers(frame: pd.DataFrame, column: str, what: str) -> np.ndarray[Any, Any]:
    values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values) | (np.abs(values) > 1e12)
    if bad.any():
        row = int(np.flatnonzero(bad)[0]) + 2
        raise ModelInputError(f"line {row}: {column!r} must be a finite {what}")
    return np.asarray(values)


def _shares(values: pd.Series, column: str) -> np.ndarray[Any, Any]:
    """Promotion shares: true/false (or yes/no, 1/0, empty: 0) or a number in 0..1."""
    text = values.astype(str).str.strip().str.lower()
    words = {"true": 1.0, "yes": 1.0, "false": 0.0, "no": 0.0, "": 0.0, "nan": 0.0}
    out = text.map(words).to_numpy(dtype=np.float64, na_value=np.nan)
    numbers = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    out = np.where(np.isnan(out), numbers, out)
    bad = ~np.isfinite(out) | (out < 0) | (out > 1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0]) + 2
        raise ModelInputError(
            f"line {row}: {column!r} must be a share of the period in 0..1 or true/false"
        )
    return np.asarray(out, dtype=np.float64)


def _period_start(frame: pd.DataFrame, spec: ImportSpec) -> tuple[pd.Series, bool]:
    """Each row's first day and whether the file is weekly."""
    if spec.column("date") in frame:
        days = pd.to_datetime(frame[spec.column("date")], format="%Y-%m-%d", errors="coerce")
        weekly = False
    elif spec.column("week") in frame:
        raw = frame[spec.column("week")]
        number = pd.to_numeric(raw, errors="coerce")
        if number.notna().all():
            bad = ((number < 1) | (number != np.round(number)) | (number > 20_000)).to_numpy()
            if bad.any():
                row = int(np.flatnonzero(bad)[0]) + 2
                raise ModelInputError(f"line {row}: a week number must be a whole number 1..20000")
            days = pd.Timestamp(spec.start) + pd.to_timedelta(7 * (number - 1), unit="D")
        else:
            days = pd.to_datetime(raw.astype(str), format="%Y-%m-%d", errors="coerce")
        weekly = True
    else:
        raise ModelInputError(
            f"the file needs a {spec.column('date')!r} (daily) or {spec.column('week')!r} "
            "(weekly) column"
        )
    if days.isna().any():
        row = int(np.flatnonzero(days.isna().to_numpy())[0]) + 2
        raise ModelInputError(f"line {row}: the date or week cannot be read")
    outside = (days < pd.Timestamp("1900-01-01")) | (days > pd.Timestamp("2199-12-31"))
    if outside.any():
        row = int(np.flatnonzero(outside.to_numpy())[0]) + 2
        raise ModelInputError(f"line {row}: the date must fall in 1900..2199")
    return days, weekly


def import_sales(frame: pd.DataFrame, spec: ImportSpec) -> dict[str, Any]:
    """The Favorita-shaped tables (``train``, ``items``, ``prices`` or ``None``) and the import's
    summary; raises ``ModelInputError`` naming the first bad line."""
    _check_spec(spec)
    if frame.empty:
        raise ModelInputError("the file has no rows")
    if spec.column("units") not in frame:
        raise ModelInputError(f"the file needs a {spec.column('units')!r} column")
    start, weekly = _period_start(frame, spec)
    table = _checked_table(frame, spec, start)
    stores = {s: k + 1 for k, s in enumerate(sorted(table["store"].unique()))}
    items = {s: k + 1 for k, s in enumerate(sorted(table["item"].unique()))}
    table["store_nbr"], table["item_nbr"] = table["store"].map(stores), table["item"].map(items)
    table = table.sort_values(["store_nbr", "item_nbr", "start"], kind="stable").reset_index(
        drop=True
    )
    gaps = _gaps(table, weekly)
    if weekly:
        table = _spread_weeks(table, spec)
    summary = {
        "frequency": "weekly" if weekly else "daily",
        "rows": int(len(frame)),
        "first_day": str(table["start"].min().date()),
        "last_day": str(table["start"].max().date()),
        "stores": {str(v): k for k, v in stores.items()},
        "items": {str(v): k for k, v in items.items()},
        "gaps": gaps,
        "spec": {
            **asdict(spec),
            "columns": dict(spec.columns),
            "day_weights": list(spec.day_weights),
        },
    }
    return {**_favorita_tables(table, list(items.values()), spec), "summary": summary}


def _checked_table(frame: pd.DataFrame, spec: ImportSpec, start: pd.Series) -> pd.DataFrame:
    """One row per input line: period start, store, item, units, promotion share and (when
    the file has one) price, each checked; a second row for a store, item and period is
    refused."""
    store, item = _labels(frame, spec, "store"), _labels(frame, spec, "item")
    units = _numbers(frame, spec.column("units"), "number of units")
    if np.any(units < 0):
        row = int(np.flatnonzero(units < 0)[0]) + 2
        raise ModelInputError(f"line {row}: units must not be negative")
    promo = np.zeros(len(frame))
    if spec.column("promotion") in frame:
        promo = _shares(frame[spec.column("promotion")], spec.column("promotion"))
    price = None
    if spec.column("price") in frame:
        price = _numbers(frame, spec.column("price"), "price")
        if np.any(price <= 0):
            row = int(np.flatnonzero(price <= 0)[0]) + 2
            raise ModelInputError(f"line {row}: a price must be above 0")
    elif spec.column("log_price") in frame:
        logs = _numbers(frame, spec.column("log_price"), "log price")
        if np.any(np.abs(logs) > 50):
            row = int(np.flatnonzero(np.abs(logs) > 50)[0]) + 2
            raise ModelInputError(f"line {row}: a log price must be within -50..50")
        price = np.exp(logs)
    table = pd.DataFrame(
        {"start": start, "store": store, "item": item, "units": np.round(units), "promo": promo}
    )
    if price is not None:
        table["price"] = price
    twice = table.duplicated(["start", "store", "item"])
    if twice.any():
        row = int(np.flatnonzero(twice.to_numpy())[0]) + 2
        raise ModelInputError(f"line {row}: a second row for the same store, item and period")
    return table


def _gaps(table: pd.DataFrame, weekly: bool) -> dict[str, list[str]]:
    """Each series' missing periods (weeks must also start 7 days apart)."""
    step = 7 if weekly else 1
    gaps: dict[str, list[str]] = {}
    for (s, i), group in table.groupby(["store", "item"], sort=True):
        apart = group["start"].diff().dt.days.dropna()
        if weekly and bool(((apart % 7) != 0).any()):
            where = int(group.index[1:][((apart % 7) != 0).to_numpy()][0])
            raise ModelInputError(
                f"store {s!r}, item {i!r}: weeks must start 7 days apart (a week starting on "
                f"{group['start'][where].date()} overlaps another)"
            )
        expected = pd.date_range(group["start"].min(), group["start"].max(), freq=f"{step}D")
        missing = expected.difference(pd.DatetimeIndex(group["start"]))
        if missing.size:
            gaps[f"{s} / {i}"] = [str(d.date()) for d in missing]
    return gaps


def _spread_weeks(table: pd.DataFrame, spec: ImportSpec) -> pd.DataFrame:
    """Each week's units spread over its 7 days by the seeded multinomial (``day_weights``)."""
    rng = np.random.default_rng(spec.seed)
    weights = np.asarray(spec.day_weights, dtype=np.float64)
    split = rng.multinomial(table["units"].to_numpy().astype(np.int64), weights / weights.sum())
    days = np.repeat(table.index.to_numpy(), 7)
    daily = table.loc[days].reset_index(drop=True)
    offset = np.tile(np.arange(7), len(table))
    # week numbers start on ``start`` whatever its weekday: day k of the week is start + k
    daily["start"] = daily["start"] + pd.to_timedelta(offset, unit="D")
    weekday = daily["start"].dt.day_of_week.to_numpy()
    daily["units"] = _by_weekday(split, table, weekday)
    return daily


def _favorita_tables(
    table: pd.DataFrame, item_numbers: list[int], spec: ImportSpec
) -> dict[str, pd.DataFrame | None]:
    """``train`` (the days with sales), ``items`` and ``prices`` (``None`` without prices)."""
    train = pd.DataFrame(
        {
            "date": table["start"].dt.strftime("%Y-%m-%d"),
            "store_nbr": table["store_nbr"].astype(int),
            "item_nbr": table["item_nbr"].astype(int),
            "unit_sales": table["units"].astype(float),
            "onpromotion": table["promo"].astype(float),
        }
    )
    train = train[train["unit_sales"] > 0].sort_values(
        ["date", "store_nbr", "item_nbr"], kind="stable"
    )
    train.insert(0, "id", np.arange(len(train)))
    item_table = pd.DataFrame(
        {
            "item_nbr": item_numbers,
            "family": "IMPORTED",
            "class": 0,
            "perishable": int(spec.perishable),
        }
    )
    prices = None
    if "price" in table:
        prices = pd.DataFrame(
            {
                "date": table["start"].dt.strftime("%Y-%m-%d"),
                "store_nbr": table["store_nbr"].astype(int),
                "item_nbr": table["item_nbr"].astype(int),
                "price": table["price"].astype(float),
            }
        )
    return {"train": train, "items": item_table, "prices": prices}


def _by_weekday(
    split: np.ndarray[Any, Any], table: pd.DataFrame, weekday: np.ndarray[Any, Any]
) -> np.ndarray[Any, Any]:
    """Day ``k`` of a week gets the draw of its weekday (``split`` is Monday first)."""
    rows = np.repeat(np.arange(len(table)), 7)
    return np.asarray(split[rows, weekday], dtype=np.float64)


def write_files(tables: dict[str, Any], out: Path) -> list[Path]:
    """Write the tables of ``import_sales`` into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "train.csv", out / "items.csv"]
    tables["train"].to_csv(paths[0], index=False)
    tables["items"].to_csv(paths[1], index=False)
    if tables["prices"] is not None:
        paths.append(out / "prices.csv")
        tables["prices"].to_csv(paths[-1], index=False)
    paths.append(out / IMPORT_FILE)
    paths[-1].write_text(json.dumps(tables["summary"], indent=1))
    return paths
