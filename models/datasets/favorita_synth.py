"""A seeded generator of Favorita-shaped files: ``train.csv``, ``items.csv``, holidays.

No package ships Favorita data, so the inventory experiments run on these files through the same
loader (``models.datasets.favorita.load_favorita``) as the real ones. Daily unit sales of item
``i`` in store ``s`` follow a negative binomial (heavy right tail; slow items have many zero
days) around

    level_i * size_s * trend * weekly_i(dow) * yearly_i(doy) * payday * holiday * promo

with weekly seasonality (weekends higher), a yearly cycle, paydays on the 15th and the last day of
the month (public-sector wages in Ecuador), national holidays (Christmas Eve up, New Year's Day
down, stores shut on Christmas Day and New Year's Day) and promotions that lift sales. As in
Kaggle's file, only rows with non-zero sales are written, ``onpromotion`` is empty before
2014-04-01, and a few rows are returns (negative sales).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

FAMILIES = ("GROCERY I", "BEVERAGES", "PRODUCE", "DAIRY", "BREAD/BAKERY", "POULTRY", "MEATS")
PERISHABLE_FAMILIES = {"PRODUCE", "DAIRY", "BREAD/BAKERY", "POULTRY", "MEATS"}


@dataclass(frozen=True)
class SynthConfig:
    n_items: int = 100
    n_stores: int = 5
    start: str = "2013-01-01"
    end: str = "2017-08-15"
    promo_rate: float = 0.08
    dispersion: float = 3.0  # negative binomial shape: smaller is heavier-tailed
    return_rate: float = 0.002
    seed: int = 0


def _holiday_factor(dates: pd.DatetimeIndex) -> tuple[np.ndarray, np.ndarray]:
    """Multiplicative holiday effect per day, and whether stores are shut."""
    factor = np.ones(dates.size)
    md = dates.strftime("%m-%d")
    factor[md == "12-24"] = 1.8
    factor[(md >= "12-18") & (md <= "12-23")] = 1.3
    factor[md == "12-31"] = 1.4
    factor[md == "01-02"] = 0.8
    factor[np.isin(md, ["05-01", "08-10", "10-09", "11-02", "11-03"])] = 1.2
    closed = np.isin(md, ["12-25", "01-01"])
    return factor, closed


@dataclass(frozen=True)
class TrueDemand:
    """The distribution the files were drawn from: per store, day and item the negative
    binomial's mean (0 where stores are shut), with shape ``dispersion``."""

    dates: pd.DatetimeIndex
    item_nbr: np.ndarray
    mean: np.ndarray  # (stores, days, items)
    dispersion: float

    def sample(
        self,
        item_nbr: int,
        days: np.ndarray,
        n: int,
        rng: np.random.Generator,
        store: int | None = None,
    ) -> np.ndarray:
        """``(n, len(days))`` draws of the item's demand summed over stores (what the panel
        holds), or in one ``store`` (its ``store_nbr``), days given as positions in ``dates``."""
        k = int(np.flatnonzero(self.item_nbr == item_nbr)[0])
        mean = self.mean[:, days, k]  # (stores, H)
        if store is not None:
            mean = mean[store - 1 : store]
        p = self.dispersion / (self.dispersion + mean)
        draws = rng.negative_binomial(self.dispersion, p, size=(n, *mean.shape))
        return np.asarray(draws.sum(axis=1), dtype=np.float64)


def generate(config: SynthConfig) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Return ``(train, items, holidays)`` frames in Kaggle's column layout."""
    train, items, holidays, _ = _generate(config)
    return train, items, holidays


def true_demand(config: SynthConfig) -> TrueDemand:
    """The distribution behind ``generate(config)``'s sales (same seed, same draws)."""
    return _generate(config)[3]


def _generate(
    config: SynthConfig,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, TrueDemand]:
    """Every file's table and the true demand, from one generator seeded by ``config.seed``
    (drawn in a fixed order: the items, the demand's shape, each store's days, the classes)."""
    rng = np.random.default_rng(config.seed)
    dates = pd.date_range(config.start, config.end, freq="D")
    n_items = config.n_items
    item_nbr = np.sort(rng.choice(np.arange(100_000, 2_200_000), n_items, replace=False))
    families = rng.choice(FAMILIES, n_items)
    holiday, closed = _holiday_factor(dates)
    base, store_size = _base_demand(dates, holiday, n_items, config.n_stores, rng)
    rows, means = [], []
    for s in range(config.n_stores):
        frame, mean = _store_sales(config, dates, item_nbr, base * store_size[s], closed, rng)
        frame.insert(1, "store_nbr", s + 1)
        rows.append(frame)
        means.append(mean)
    train = pd.concat(rows, ignore_index=True).sort_values(
        ["date", "store_nbr", "item_nbr"], kind="stable"
    )
    train.insert(0, "id", np.arange(len(train)))
    items = pd.DataFrame(
        {
            "item_nbr": item_nbr,
            "family": families,
            "class": rng.integers(1000, 3000, n_items),
            "perishable": [int(f in PERISHABLE_FAMILIES) for f in families],
        }
    )
    truth = TrueDemand(dates, item_nbr, np.stack(means), config.dispersion)
    return train, items, _holidays_table(dates, holiday, closed), truth


def _base_demand(
    dates: pd.DatetimeIndex,
    holiday: np.ndarray,
    n_items: int,
    n_stores: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Each day's mean demand per item before stores and promotions ``(days, items)``, and
    each store's size: level x trend x weekly x yearly x payday x holiday."""
    level = rng.lognormal(mean=1.0, sigma=1.2, size=n_items)  # some items sell < 1 a day
    store_size = rng.lognormal(mean=0.0, sigma=0.4, size=n_stores)
    t = np.arange(dates.size) / 365.25
    trend = 1.0 + 0.05 * t
    dow = dates.day_of_week.to_numpy()
    weekly_shape = np.array([0.9, 0.85, 0.85, 0.9, 1.05, 1.3, 1.25])
    weekly_amp = rng.uniform(0.5, 1.5, n_items)
    weekly = 1.0 + weekly_amp[None, :] * (weekly_shape[dow][:, None] - 1.0)
    phase = rng.uniform(0, 2 * np.pi, n_items)
    yearly = 1.0 + rng.uniform(0.05, 0.3, n_items)[None, :] * np.sin(
        2 * np.pi * dates.day_of_year.to_numpy()[:, None] / 365.25 + phase[None, :]
    )
    payday_days = (dates.day == 15) | dates.is_month_end
    after_payday = (dates.day == 16) | (dates.day == 1)
    payday = np.where(payday_days, 1.2, np.where(after_payday, 1.1, 1.0))
    days = (payday * holiday)[:, None]
    return level[None, :] * trend[:, None] * weekly * yearly * days, store_size


def _store_sales(
    config: SynthConfig,
    dates: pd.DatetimeIndex,
    item_nbr: np.ndarray,
    base: np.ndarray,
    closed: np.ndarray,
    rng: np.random.Generator,
) -> tuple[pd.DataFrame, np.ndarray]:
    """One store's sales rows (promotions, negative binomial demand, returns; ``onpromotion``
    unknown before April 2014, as in Favorita) and its true mean demand."""
    n_days, n_items = base.shape
    promo = rng.uniform(size=(n_days, n_items)) < config.promo_rate
    lift = np.where(promo, rng.uniform(1.3, 2.0, size=(n_days, n_items)), 1.0)
    mean = base * lift
    p = config.dispersion / (config.dispersion + mean)
    sales = rng.negative_binomial(config.dispersion, p).astype(np.float64)
    sales[closed, :] = 0.0
    returns = rng.uniform(size=sales.shape) < config.return_rate
    sales[returns] = -rng.integers(1, 4, size=int(returns.sum())).astype(np.float64)
    day_idx, item_idx = np.nonzero(sales)
    promo_known = dates >= pd.Timestamp("2014-04-01")
    frame = pd.DataFrame(
        {
            "date": dates[day_idx].strftime("%Y-%m-%d"),
            "item_nbr": item_nbr[item_idx],
            "unit_sales": sales[day_idx, item_idx],
            "onpromotion": pd.Series(promo[day_idx, item_idx], dtype=object).where(
                promo_known[day_idx], None
            ),
        }
    )
    return frame, np.where(closed[:, None], 0.0, mean)


def _holidays_table(
    dates: pd.DatetimeIndex, holiday: np.ndarray, closed: np.ndarray
) -> pd.DataFrame:
    md = dates.strftime("%m-%d")
    return pd.DataFrame(
        {
            "date": dates[holiday != 1.0].strftime("%Y-%m-%d").tolist()
            + dates[closed].strftime("%Y-%m-%d").tolist(),
            "type": "Holiday",
            "locale": "National",
            "locale_name": "Ecuador",
            "description": [f"holiday {m}" for m in md[holiday != 1.0]]
            + [f"closed {m}" for m in md[closed]],
            "transferred": False,
        }
    )


SYNTH_FILE = "synth.json"  # the generator's configuration, beside the files it wrote


def write(config: SynthConfig, out: Path) -> list[Path]:
    """Write the three files into ``out`` (and ``synth.json``, what made them); returns their
    paths."""
    train, items, holidays = generate(config)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "train.csv", out / "items.csv", out / "holidays_events.csv", out / SYNTH_FILE]
    train.to_csv(paths[0], index=False)
    items.to_csv(paths[1], index=False)
    holidays.to_csv(paths[2], index=False)
    paths[3].write_text(json.dumps(asdict(config), indent=1))
    return paths


def written_config(folder: Path) -> SynthConfig | None:
    """The configuration that wrote ``folder``'s files (``None``: not written by ``write``)."""
    path = folder / SYNTH_FILE
    return SynthConfig(**json.loads(path.read_text())) if path.is_file() else None
