from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from caldec.models.datasets.bandit_tables import DatasetUnavailable
from caldec.models.datasets.favorita import load_favorita
from caldec.models.datasets.favorita_synth import SynthConfig, generate, write
from caldec.models.errors import ModelInputError

# A few rows in Kaggle's exact layout: only days with a sale appear; onpromotion is empty early;
# one return (negative unit_sales).
TRAIN_CSV = """id,date,store_nbr,item_nbr,unit_sales,onpromotion
0,2014-01-01,1,103665,7.0,
1,2014-01-01,2,103665,3.0,
2,2014-01-01,1,105574,1.0,
3,2014-01-03,1,103665,5.0,
4,2014-01-03,1,105574,-2.0,
5,2014-01-03,2,105574,4.0,
6,2014-01-04,1,108079,1.0,False
7,2014-01-04,1,103665,2.0,True
"""
ITEMS_CSV = """item_nbr,family,class,perishable
103665,BREAD/BAKERY,2712,1
105574,GROCERY I,1045,0
108079,GROCERY I,1030,0
"""


@pytest.fixture
def kaggle_dir(tmp_path: Path) -> Path:
    (tmp_path / "train.csv").write_text(TRAIN_CSV)
    (tmp_path / "items.csv").write_text(ITEMS_CSV)
    return tmp_path


def test_loader_reads_kaggle_files_fills_missing_days_and_separates_returns(
    kaggle_dir: Path,
) -> None:
    panel = load_favorita(
        kaggle_dir, n_items=2, start="2014-01-01", end="2014-01-04", rank_end="2014-01-04"
    )
    assert panel.items == [103665, 105574]  # 17 and 5 units sold: the top two
    assert panel.dates.size == 4
    np.testing.assert_array_equal(panel.demand[:, 0], [10, 0, 5, 2])  # 01-02 had no rows
    np.testing.assert_array_equal(panel.demand[:, 1], [1, 0, 4, 0])
    np.testing.assert_array_equal(panel.returns[:, 1], [0, 0, 2, 0])
    assert panel.perishable.tolist() == [True, False]
    one_store = load_favorita(
        kaggle_dir, n_items=1, start="2014-01-01", end="2014-01-04", rank_end="2014-01-04", store=2
    )
    assert one_store.items == [105574]  # store 2 sold 4 of it and 3 of 103665
    np.testing.assert_array_equal(one_store.demand[:, 0], [0, 0, 4, 0])
    assert panel.between("2014-01-03", "2014-01-04").demand.shape == (2, 2)


def test_loader_without_files_says_how_to_get_them(tmp_path: Path) -> None:
    with pytest.raises(DatasetUnavailable, match="inventory synth"):
        load_favorita(tmp_path)


def test_synthetic_files_have_the_structure_of_retail_sales(tmp_path: Path) -> None:
    config = SynthConfig(n_items=12, n_stores=2, start="2014-01-01", end="2015-12-31", seed=3)
    train, items, _ = generate(config)
    assert list(train.columns) == [
        "id",
        "date",
        "store_nbr",
        "item_nbr",
        "unit_sales",
        "onpromotion",
    ]
    assert list(items.columns) == ["item_nbr", "family", "class", "perishable"]
    assert (train["unit_sales"] != 0).all() and (train["unit_sales"] < 0).any()
    assert train.loc[train["date"] < "2014-04-01", "onpromotion"].isna().all()
    assert not train["date"].str.endswith("12-25").any()  # stores are shut on Christmas Day
    write(config, tmp_path)
    panel = load_favorita(
        tmp_path, n_items=12, start="2014-01-01", end="2015-12-31", rank_end="2015-12-31"
    )
    total = panel.demand.sum(axis=1)
    weekday = pd.Series(total, index=panel.dates).groupby(panel.dates.day_of_week).mean()
    assert weekday[5] > 1.2 * weekday[1]  # Saturdays sell more than Tuesdays
    days = pd.Series(total, index=panel.dates)
    paydays = days[(panel.dates.day == 15) | panel.dates.is_month_end]
    assert paydays.mean() > 1.1 * days[(panel.dates.day >= 5) & (panel.dates.day <= 12)].mean()
    slowest = panel.demand[:, -1]
    assert (slowest == 0).mean() > 0.05  # intermittent zero days for slow items
    assert np.percentile(panel.demand[:, 0], 99) > 2 * np.median(panel.demand[:, 0])
    again, _, _ = generate(config)
    pd.testing.assert_frame_equal(train, again)  # a seed reproduces the files


def test_cli_writes_synthetic_files(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli,
        [
            "inventory",
            "synth",
            "--out",
            str(tmp_path),
            "--items",
            "3",
            "--stores",
            "1",
            "--start",
            "2016-01-01",
            "--end",
            "2016-02-01",
        ],
    )
    assert result.exit_code == 0, result.output
    written = {p.name for p in tmp_path.iterdir()}
    # synth.json: what made the files (the oracle arm rebuilds their true distribution from it)
    assert written == {"train.csv", "items.csv", "holidays_events.csv", "synth.json"}


def test_a_calendar_is_checked_and_selects_its_test_days() -> None:
    from caldec.models.datasets.favorita import PAPER, Calendar

    assert (PAPER.train_end, PAPER.test_start) == ("2016-05-31", "2016-06-01")
    mine = Calendar("2015-01-01", "2015-12-31", "2016-01-01", "2016-01-10")
    dates = pd.date_range("2015-12-25", "2016-01-20", freq="D")
    assert dates[mine.test_days(dates)].tolist() == list(pd.date_range("2016-01-01", "2016-01-10"))
    for bad in (
        ("2015-01-01", "2015-13-01", "2016-01-01", "2016-01-10"),  # no month 13
        ("2015-01-01", "2016-01-01", "2016-01-01", "2016-01-10"),  # test starts inside training
        ("2015-01-01", "2015-12-31", "2016-02-01", "2016-01-10"),  # test ends before it starts
        ("1/1/2015", "2015-12-31", "2016-01-01", "2016-01-10"),  # not ISO
    ):
        with pytest.raises(ModelInputError):
            Calendar(*bad)


def test_the_true_distribution_is_what_the_files_were_drawn_from(tmp_path) -> None:
    from caldec.models.datasets.favorita import load_favorita
    from caldec.models.datasets.favorita_synth import (
        SynthConfig,
        true_demand,
        write,
        written_config,
    )

    config = SynthConfig(n_items=3, n_stores=2, start="2014-01-01", end="2016-08-31", seed=3)
    write(config, tmp_path)
    assert written_config(tmp_path) == config
    truth = true_demand(config)
    panel = load_favorita(tmp_path, n_items=3, start="2014-01-01", end="2016-08-31")
    days = truth.dates.get_indexer(panel.dates)
    expected = truth.mean.sum(axis=0)[days][:, [list(truth.item_nbr).index(i) for i in panel.items]]
    # the files' total sales match the generator's means within 4 negative-binomial standard
    # deviations of the total (returns aside: 0.2% of store-days)
    per_store = truth.mean[:, days][:, :, [list(truth.item_nbr).index(i) for i in panel.items]]
    sd = np.sqrt((per_store + per_store**2 / truth.dispersion).sum(axis=(0, 1)))
    gap = np.abs(panel.demand.sum(axis=0) - expected.sum(axis=0))
    assert np.all(gap < 4 * sd + 0.005 * expected.sum(axis=0)), (gap, sd)
