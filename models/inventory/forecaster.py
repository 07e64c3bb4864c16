"""Train, recalibrate and persist the demand forecaster on a ``SalesPanel``.

[ours] Split of the paper's training range: its last 20% of days are the calibration days (a
held-out, time-ordered set the network never trains on); the recalibrators are fit there, and
the calibration error is measured on the test range before and after recalibration.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from caldec import __version__
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.inventory.features import design, item_scale, n_features
from caldec.models.persistence import decode_state, encode_state
from caldec.models.types import FloatArray

if TYPE_CHECKING:  # torch loads only when a demand model is trained or read (start-up speed)
    from caldec.models.inventory.demand_model import DemandModel, DemandModelConfig


def series_index_of(
    items: list[int], stores: list[int] | None
) -> dict[tuple[str | None, str], int]:
    """``(store, item)`` (``store`` ``None`` for series summed over stores) -> series."""
    if stores is None:
        return {(None, str(i)): k for k, i in enumerate(items)}
    return {(str(s), str(i)): k for k, (s, i) in enumerate(zip(stores, items, strict=True))}


def calendar_of(metrics: dict[str, Any]) -> Calendar:
    """The calendar an artifact's metrics store (the paper's when they store none)."""
    stored = metrics.get("calendar")
    return Calendar(**stored) if isinstance(stored, dict) else PAPER


@dataclass
class DemandForecaster:
    """A trained model with the series it knows and their scales: one per item (summed over
    stores), or with ``stores`` one per store and item (``caldec inventory train --by store``)."""

    model: DemandModel
    items: list[int]
    scale: FloatArray
    metrics: dict[str, Any]
    stores: list[int] | None = None

    def series_index(self) -> dict[tuple[str | None, str], int]:
        """``(store, item)`` (``store`` ``None`` when forecasting per item) -> series."""
        return series_index_of(self.items, self.stores)

    @property
    def calendar(self) -> Calendar:
        """The ranges it was trained and tested on (the paper's for artifacts made before
        they were stored)."""
        return calendar_of(self.metrics)

    def forecast(
        self,
        x: FloatArray,
        item_index: np.ndarray[Any, Any],
        seed: int = 0,
        calibrated: bool = True,
    ) -> tuple[FloatArray, FloatArray, list[Any]]:
        """Unscaled ``(mean, std)`` per day ahead for feature rows ``x`` of the given items,
        and the recalibrators to sample with: calibrated, the std is the variance-scaled one
        the recalibrators apply to (``DemandModel.fit_recalibration``); uncalibrated, the raw
        MC-dropout std and ``None`` recalibrators."""
        mean, std = self.model.predict(x, seed=seed)
        s = self.scale[item_index][:, None]
        if not calibrated:
            return mean * s, std * s, [None] * self.model.config.horizon
        scaled = std * self.model.variance_scale_[None, :]
        return mean * s, scaled * s, list(self.model.recalibrators_)

    @property
    def variance_scale(self) -> FloatArray:
        """Per day ahead, the factor from the raw MC-dropout std to the recalibrators' base."""
        return self.model.variance_scale_


def _rows(
    x: FloatArray, y: FloatArray, mask: np.ndarray[Any, Any]
) -> tuple[FloatArray, FloatArray]:
    return x[mask].reshape(-1, x.shape[2]), y[mask].reshape(-1, y.shape[2])


def train_forecaster(
    panel: SalesPanel,
    config: DemandModelConfig | None = None,
    progress: Callable[[int, float], None] | None = None,
    calibration_fraction: float = 0.2,
    calendar: Calendar = PAPER,
) -> DemandForecaster:
    from caldec.models.inventory.demand_model import DemandModel, DemandModelConfig

    config = config or DemandModelConfig(n_features=n_features())
    dates = panel.dates
    train_end = pd.Timestamp(calendar.train_end)
    train_days = (dates >= pd.Timestamp(calendar.train_start)) & (dates <= train_end)
    scale = item_scale(panel.demand[train_days])
    x, y, valid = design(panel.demand, dates, scale, config.horizon)
    train_dates = dates[train_days]
    cut = train_dates[int(len(train_dates) * (1 - calibration_fraction))]
    # targets reach `horizon` days ahead: stop training rows that far before the cut
    fit_mask = valid & train_days & (dates < cut - pd.Timedelta(days=config.horizon))
    cal_mask = valid & (dates >= cut) & (dates <= train_end - pd.Timedelta(days=config.horizon))
    test_mask = valid & calendar.test_days(dates)
    model = DemandModel(config).fit(*_rows(x, y, fit_mask), progress=progress)
    cal_x, cal_y = _rows(x, y, cal_mask)
    mean, std = model.predict(cal_x, seed=config.seed)
    model.fit_recalibration(mean, std, cal_y)
    metrics: dict[str, Any] = {
        "by": "store" if panel.stores is not None else "item",
        "n_train": int(fit_mask.sum() * len(panel.items)),
        "n_calibration": int(cal_y.shape[0]),
        "calibration_start": str(cut.date()),
        "calendar": asdict(calendar),
    }
    if test_mask.any():
        test_x, test_y = _rows(x, y, test_mask)
        test_mean, test_std = model.predict(test_x, seed=config.seed + 1)
        errors = model.calibration_errors(test_mean, test_std, test_y)
        metrics.update(
            {
                "test_calibration_error_raw": errors["raw"],
                "test_calibration_error_recalibrated": errors["recalibrated"],
                "test_rmse_scaled": float(np.sqrt(np.mean((test_mean - test_y) ** 2))),
                "test_rmse_scaled_rolling7": float(
                    np.sqrt(np.mean((test_x[:, 4:5] - test_y) ** 2))
                ),
            }
        )
    stores = list(panel.stores) if panel.stores is not None else None
    return DemandForecaster(model, list(panel.items), scale, metrics, stores)


def to_bytes(forecaster: DemandForecaster) -> bytes:
    """The forecaster's weights, items, scales and recalibrators as npz bytes."""
    state: dict[str, Any] = {
        "model": forecaster.model.to_state(),
        "scale": forecaster.scale,
    }
    return encode_series(state, forecaster.items, forecaster.stores)


def from_bytes(
    blob: bytes, config: DemandModelConfig, metrics: dict[str, Any] | None = None
) -> DemandForecaster:
    from caldec.models.inventory.demand_model import DemandModel

    state = decode_state(blob)
    model = DemandModel.from_state(config, state["model"])
    items, stores = decode_series(state)
    scale = np.asarray(state["scale"], dtype=np.float64)
    return DemandForecaster(model, items, scale, metrics or {}, stores)


def encode_series(state: dict[str, Any], items: list[int], stores: list[int] | None) -> bytes:
    """A forecaster's ``state`` with its series (items, and stores when by store) as bytes,
    every recipe's layout."""
    state = {**state, "items": np.array(items)}
    if stores is not None:
        state["stores"] = np.array(stores)
    return encode_state(state)


def decode_series(state: dict[str, Any]) -> tuple[list[int], list[int] | None]:
    """The series ``encode_series`` stored: the items, and the stores (None: summed)."""
    stores = state.get("stores")
    items = [int(i) for i in np.asarray(state["items"])]
    return items, None if stores is None else [int(s) for s in np.asarray(stores)]


def write_artifact(folder: Path, blob: bytes, meta: dict[str, Any]) -> Path:
    """Write ``demand-vN.npz`` (``blob``) and ``demand-vN.json`` (``meta`` with the version and
    caldec's) with the next free ``N`` in ``folder``; returns the npz. Every recipe's ``save``."""
    folder.mkdir(parents=True, exist_ok=True)
    taken = [int(p.stem.split("-v")[1]) for p in folder.glob("demand-v*.npz")]
    version = max(taken, default=0) + 1
    path = folder / f"demand-v{version}.npz"
    path.write_bytes(blob)
    meta = {"version": version, **meta, "caldec": __version__}
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    return path


def save(forecaster: DemandForecaster, folder: Path) -> Path:
    """Write ``demand-vN.npz`` and ``demand-vN.json`` with the next free ``N``; returns the npz."""
    meta = {"config": asdict(forecaster.model.config), "metrics": forecaster.metrics}
    return write_artifact(folder, to_bytes(forecaster), meta)


def load(path: Path) -> DemandForecaster:
    from caldec.models.inventory.demand_model import DemandModelConfig

    meta = json.loads(path.with_suffix(".json").read_text())
    return from_bytes(path.read_bytes(), DemandModelConfig(**meta["config"]), meta["metrics"])
