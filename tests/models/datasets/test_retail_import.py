"""A user's weekly or daily sales file into Favorita-shaped files: the weekly split keeps every
unit, is reproducible by seed, carries promotions and prices, and bad lines are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caldec.models.datasets.favorita import Calendar, load_panel
from caldec.models.datasets.known_ahead import load_known_ahead
from caldec.models.datasets.retail_import import ImportSpec, import_sales, write_files
from caldec.models.errors import ModelInputError

RETAIL = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "retail"


def _weekly(weeks: int = 10) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = [
        {"wk": w, "shop": shop, "sku": sku, "qty": int(rng.integers(0, 500)),
         "promo": float(w % 3 == 0), "cost": 2.0 + 0.1 * w}
        for w in range(1, weeks + 1) for shop in ("north", "south") for sku in ("a", "b")
    ]  # fmt: skip
    return pd.DataFrame(rows)


SPEC = ImportSpec(
    columns={"week": "wk", "store": "shop", "item": "sku", "units": "qty", "promotion": "promo",
             "price": "cost"},
    start="2001-01-01",
)  # fmt: skip


def test_weekly_split_keeps_every_unit_of_every_week() -> None:
    frame = _weekly()
    tables = import_sales(frame, SPEC)
    train = tables["train"]
    summary = tables["summary"]
    train["week"] = (pd.to_datetime(train["date"]) - pd.Timestamp("2001-01-01")).dt.days // 7 + 1
    stores = {v: int(k) for k, v in summary["stores"].items()}
    items = {v: int(k) for k, v in summary["items"].items()}
    got = train.groupby(["week", "store_nbr", "item_nbr"])["unit_sales"].sum()
    for row in frame.itertuples():
        key = (row.wk, stores[row.shop], items[row.sku])
        assert got.get(key, 0.0) == row.qty


def test_same_seed_same_files_and_another_seed_another_split() -> None:
    a = import_sales(_weekly(), SPEC)["train"]
    b = import_sales(_weekly(), SPEC)["train"]
    c = import_sales(_weekly(), ImportSpec(columns=SPEC.columns, start=SPEC.start, seed=1))["train"]
    pd.testing.assert_frame_equal(a, b)
    assert not a["unit_sales"].equals(c["unit_sales"])


def test_day_weights_send_no_units_to_a_zero_weight_day() -> None:
    spec = ImportSpec(columns=SPEC.columns, start=SPEC.start, day_weights=(1, 1, 1, 1, 1, 1, 0))
    train = import_sales(_weekly(), spec)["train"]
    assert not (pd.to_datetime(train["date"]).dt.day_of_week == 6).any()


def test_promotions_and_prices_read_back_by_day(tmp_path: Path) -> None:
    write_files(import_sales(_weekly(), SPEC), tmp_path)
    calendar = Calendar("2001-01-01", "2001-02-11", "2001-02-12", "2001-03-11")
    panel = load_panel(tmp_path, n_items=2, calendar=calendar, by_store=True)
    known = load_known_ahead(tmp_path, panel)
    week = (panel.dates - pd.Timestamp("2001-01-01")).days // 7 + 1
    on_promo = np.asarray(week % 3 == 0, dtype=float)
    days_with_sales = panel.demand[:, 0] > 0
    np.testing.assert_array_equal(known.promo[days_with_sales, 0], on_promo[days_with_sales])
    assert known.price is not None
    np.testing.assert_allclose(known.price[:, 0], 2.0 + 0.1 * np.asarray(week))


def test_weeks_given_as_dates_must_not_overlap() -> None:
    frame = pd.DataFrame(
        {"week": ["2020-01-06", "2020-01-08"], "store": "a", "item": "b", "units": [7, 7]}
    )
    with pytest.raises(ModelInputError, match="7 days apart"):
        import_sales(frame, ImportSpec())


def test_missing_weeks_are_listed() -> None:
    frame = _weekly()
    frame = frame[~((frame["wk"] == 4) & (frame["shop"] == "north") & (frame["sku"] == "a"))]
    gaps = import_sales(frame, SPEC)["summary"]["gaps"]
    assert gaps == {"north / a": ["2001-01-22"]}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.assign(qty=f["qty"].astype(object).where(f.index != 3, "1e308")), "line 5"),
        (
            lambda f: f.assign(qty=f["qty"].where(f.index != 2, -4)),
            "line 4: units must not be negative",
        ),
        (lambda f: f.assign(shop=f["shop"].where(f.index != 1, "no\x00rth")), "line 3"),
        (lambda f: pd.concat([f, f.iloc[[0]]], ignore_index=True), "a second row"),
        (lambda f: f.assign(wk=f["wk"].astype(object).where(f.index != 0, "soon")), "line 2"),
        (lambda f: f.drop(columns=["qty"]), "'qty' column"),
        (lambda f: f.assign(cost=f["cost"].where(f.index != 5, 0.0)), "line 7: a price must"),
        (
            lambda f: f.assign(promo=f["promo"].astype(object).where(f.index != 2, "maybe")),
            "line 4",
        ),
        (lambda f: f.assign(promo=f["promo"].where(f.index != 2, 50.0)), "line 4"),
        (lambda f: f.assign(wk=f["wk"].astype(object).where(f.index != 1, "1e308")), "line 3"),
        (lambda f: f.iloc[0:0], "no rows"),
    ],
)
def test_bad_lines_are_named(change, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ModelInputError, match=message):
        import_sales(change(_weekly()), SPEC)


def test_the_real_tuna_file_imports_and_keeps_its_units(tmp_path: Path) -> None:
    raw = pd.read_csv(RETAIL / "tuna_weekly.csv.gz")
    tables = import_sales(raw, ImportSpec(columns={"item": "brand"}, start="1989-09-14"))
    assert tables["train"]["unit_sales"].sum() == pytest.approx(raw["units"].round().sum())
    assert len(tables["summary"]["items"]) == 7
    assert "1 / 1" in tables["summary"]["gaps"]  # Dominick's weeks 211.. have holes
