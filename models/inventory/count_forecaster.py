"""The count forecaster: gradient-boosted trees (LightGBM, Poisson objective) on what a store
knows ahead, a negative binomial per day ahead, a guarded isotonic recalibrator and a Gaussian
copula across the days ahead.

[ours] The recipe behind most top M5 entries: one LightGBM model over every series and day
ahead (``models.inventory.count_features``), trained on the first 80% of the training days on
the Poisson deviance of the scaled demand. On the last 20% (the calibration days, never trained
on), in order:
1. the negative binomial size ``r_h`` of each day ahead, by maximum likelihood
   (``count_distribution.fit_size``; the Poisson when the data are not over-dispersed);
2. an isotonic recalibrator per day ahead (the paper's Algorithm 1), fit on the randomized PITs
   of the older 75% of those days and *served only if it beats the identity* (eq. 2 on the
   newest 25%); otherwise the negative binomial is served as it is;
3. the correlation of the normal scores of the (recalibrated) PITs across the days ahead, which
   the planner's scenarios keep (``count_distribution.sample_paths``).

``uncalibrated`` forecasts are the model's own: Poisson, days independent.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from caldec.models import __version__
from caldec.models.calibration.metrics import calibration_error
from caldec.models.calibration.recalibrators import IsotonicRecalibrator, recalibrator_from_state
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.errors import ModelInputError, NotFittedError
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_features import CATEGORICAL, HISTORY, NAMES, SeriesInfo, rows
from caldec.models.inventory.features import item_scale
from caldec.models.persistence import decode_state, encode_state
from caldec.models.types import FloatArray

RECIPE = "count-gbm"


@dataclass(frozen=True)
class CountModelConfig:
    horizon: int = 5
    n_trees: int = 400
    learning_rate: float = 0.05
    num_leaves: int = 31
    min_data_in_leaf: int = 50
    calibration_fraction: float = 0.2
    check_fraction: float = (
        0.25  # newest share of the calibration days the recalibrator is judged on
    )
    seed: int = 0
    threads: int = 2


@dataclass
class CountForecaster:
    config: CountModelConfig
    booster: Any
    info: SeriesInfo
    items: list[int]
    stores: list[int] | None
    holidays: frozenset[str]
    size: FloatArray  # negative binomial size per day ahead (inf: Poisson)
    recalibrators: list[IsotonicRecalibrator | None]
    correlation: FloatArray
    metrics: dict[str, Any] = field(default_factory=dict)
    recipe: str = RECIPE

    @property
    def calendar(self) -> Calendar:
        stored = self.metrics.get("calendar")
        return Calendar(**stored) if isinstance(stored, dict) else PAPER

    def series_index(self) -> dict[tuple[str | None, str], int]:
        if self.stores is None:
            return {(None, str(i)): k for k, i in enumerate(self.items)}
        return {
            (str(s), str(i)): k
            for k, (s, i) in enumerate(zip(self.stores, self.items, strict=True))
        }

    def mean(self, x: FloatArray, series: np.ndarray[Any, Any]) -> FloatArray:
        """Unscaled forecast means of rows ``x`` of ``series`` (one per row)."""
        if self.booster is None:
            raise NotFittedError("the count forecaster is not fitted")
        scaled = np.asarray(self.booster.predict(x, num_threads=1), dtype=np.float64)
        return np.asarray(np.maximum(scaled * self.info.scale[series], 0.0), dtype=np.float64)

    def paths(
        self, mu: FloatArray, n_samples: int, rng: np.random.Generator, calibrated: bool = True
    ) -> FloatArray:
        """``(S, H)`` demand scenarios for one series' means ``mu`` ``(H,)``."""
        if not calibrated:
            return nb.sample_paths(mu, nb.POISSON, n_samples, rng)
        return nb.sample_paths(mu, self.size, n_samples, rng, self.correlation, self.recalibrators)

    def pit(
        self, y: FloatArray, mu: FloatArray, rng: np.random.Generator, stage: str
    ) -> FloatArray:
        """Randomized PITs ``(n, H)`` at ``stage``: ``raw`` (Poisson), ``negbin`` or
        ``recalibrated`` (the negative binomial through the served recalibrators)."""
        size = np.full(mu.shape[1], nb.POISSON) if stage == "raw" else self.size
        p = nb.randomized_pit(y, mu, size[None, :], rng)
        if stage == "recalibrated":
            for h, recal in enumerate(self.recalibrators):
                if recal is not None:
                    p[:, h] = recal.transform(p[:, h])
        return p


def panel_rows(
    panel: SalesPanel,
    known: KnownAhead,
    info: SeriesInfo,
    order_days: np.ndarray[Any, Any],
    horizon: int,
) -> tuple[
    FloatArray, FloatArray, np.ndarray[Any, Any], np.ndarray[Any, Any], np.ndarray[Any, Any]
]:
    return rows(
        panel.demand, panel.dates, known.promo, known.price, known.holiday_flags(panel.dates),
        info, np.asarray(order_days, dtype=np.int64), horizon,
    )  # fmt: skip


def series_info(
    panel: SalesPanel, known: KnownAhead, train_days: np.ndarray[Any, Any]
) -> SeriesInfo:
    stores = panel.stores if panel.stores is not None else [0] * len(panel.items)
    store_codes = {s: k for k, s in enumerate(sorted(set(stores)))}
    item_codes = {i: k for k, i in enumerate(sorted(set(panel.items)))}
    price_ref = np.full(len(panel.items), np.nan)
    if known.price is not None:
        with np.errstate(all="ignore"):
            price_ref = np.nanmedian(np.where(train_days[:, None], known.price, np.nan), axis=0)
    return SeriesInfo(
        item_scale(panel.demand[train_days]),
        np.array([store_codes[s] for s in stores], dtype=np.int64),
        np.array([item_codes[i] for i in panel.items], dtype=np.int64),
        price_ref,
    )


def _by_forecast(values: FloatArray, horizon: int) -> FloatArray:
    return values.reshape(-1, horizon)


def train_count_forecaster(
    panel: SalesPanel,
    known: KnownAhead,
    config: CountModelConfig = CountModelConfig(),
    calendar: Calendar = PAPER,
) -> CountForecaster:
    import lightgbm as lgb

    dates, horizon = panel.dates, config.horizon
    train_days = np.asarray(
        (dates >= pd.Timestamp(calendar.train_start)) & (dates <= pd.Timestamp(calendar.train_end))
    )
    if train_days.sum() < HISTORY + 2 * horizon + 10:
        raise ModelInputError("too few training days for the count forecaster")
    info = series_info(panel, known, train_days)
    idx = np.flatnonzero(train_days)
    first = max(int(idx[0]), HISTORY)
    last = int(idx[-1]) - horizon + 1  # every target inside the training range
    cut = int(idx[int(len(idx) * (1 - config.calibration_fraction))])
    fit_days = np.arange(first, cut - horizon + 1)
    cal_days = np.arange(cut, last + 1)
    x, y, _, _, _ = panel_rows(panel, known, info, fit_days, horizon)
    data = lgb.Dataset(
        x, y, feature_name=list(NAMES), categorical_feature=list(CATEGORICAL), free_raw_data=True
    )
    params = {
        "objective": "poisson",
        "learning_rate": config.learning_rate,
        "num_leaves": config.num_leaves,
        "min_data_in_leaf": config.min_data_in_leaf,
        "feature_fraction": 0.9,
        "bagging_fraction": 0.8,
        "bagging_freq": 1,
        "seed": config.seed,
        "deterministic": True,
        "force_row_wise": True,
        "num_threads": config.threads,
        "verbose": -1,
    }
    booster = lgb.train(params, data, num_boost_round=config.n_trees)
    model = CountForecaster(
        config, booster, info, list(panel.items),
        list(panel.stores) if panel.stores is not None else None, known.holidays,
        np.full(horizon, nb.POISSON), [None] * horizon, np.eye(horizon),
    )  # fmt: skip
    cx, cy, ct, _, _ = panel_rows(panel, known, info, cal_days, horizon)
    k_series = np.tile(np.arange(len(panel.items)), cal_days.size)
    mu = _by_forecast(model.mean(cx, np.repeat(k_series, horizon)), horizon)
    target = _by_forecast(cy * info.scale[np.repeat(k_series, horizon)], horizon)
    model.size = np.array([nb.fit_size(target[:, h], mu[:, h]) for h in range(horizon)])
    rng = np.random.default_rng([config.seed, 1])
    pit = model.pit(target, mu, rng, "negbin")
    days_of = _by_forecast(ct, horizon)[:, 0]
    check = days_of >= cal_days[int(cal_days.size * (1 - config.check_fraction))]
    per_day = []
    for h in range(horizon):
        candidate = IsotonicRecalibrator().fit(pit[~check, h])
        identity = calibration_error(pit[check, h])
        recal = calibration_error(candidate.transform(pit[check, h]))
        served = recal < identity
        model.recalibrators[h] = candidate if served else None
        per_day.append(
            {"day_ahead": h, "identity": identity, "candidate": recal, "served": bool(served)}
        )
    model.correlation = nb.error_correlation(model.pit(target, mu, rng, "recalibrated"))
    model.metrics = {
        "recipe": RECIPE,
        "by": "store" if panel.stores is not None else "item",
        "calendar": asdict(calendar),
        "n_train_rows": int(x.shape[0]),
        "n_calibration_forecasts": int(mu.shape[0]),
        "calibration_start": str(dates[cut].date()),
        "negbin_size": [None if not np.isfinite(r) else float(r) for r in model.size],
        "recalibrator_check": per_day,
        "error_correlation": model.correlation.tolist(),
        "features": list(NAMES),
    }
    test_days = np.flatnonzero(calendar.test_days(dates))
    test_days = test_days[(test_days >= HISTORY) & (test_days + horizon <= dates.size)]
    if test_days.size:
        model.metrics["test"] = evaluate(model, panel, known, test_days)
    return model


def evaluate(
    model: CountForecaster, panel: SalesPanel, known: KnownAhead, order_days: np.ndarray[Any, Any]
) -> dict[str, Any]:
    """Held-out scores per day ahead: eq. 2 of the raw (Poisson), negative binomial and
    recalibrated forecasts, the share of demand above the 95% quantile, the mean log score."""
    horizon = model.config.horizon
    x, y, _, k, _ = panel_rows(panel, known, model.info, order_days, horizon)
    series = k
    mu = _by_forecast(model.mean(x, series), horizon)
    target = _by_forecast(y * model.info.scale[series], horizon)
    rng = np.random.default_rng([model.config.seed, 2])
    out: dict[str, Any] = {"n": int(mu.shape[0])}
    for stage in ("raw", "negbin", "recalibrated"):
        pit = model.pit(target, mu, rng, stage)
        out[f"eq2_{stage}"] = [calibration_error(pit[:, h]) for h in range(horizon)]
        out[f"above_q95_{stage}"] = [float(np.mean(pit[:, h] > 0.95)) for h in range(horizon)]
    size = model.size[None, :]
    out["log_score_negbin"] = float(np.mean(nb.log_score(target, mu, size)))
    out["log_score_poisson"] = float(np.mean(nb.log_score(target, mu, nb.POISSON)))
    out["mae"] = float(np.mean(np.abs(target - mu)))
    rolling = x[:, NAMES.index("mean7")].reshape(-1, horizon) * model.info.scale[series].reshape(
        -1, horizon
    )
    out["mae_rolling7"] = float(np.mean(np.abs(target - rolling)))
    return out


def to_bytes(model: CountForecaster) -> bytes:
    state: dict[str, Any] = {
        "recipe": np.array(model.recipe),
        "booster": np.frombuffer(model.booster.model_to_string().encode(), dtype=np.uint8),
        "scale": model.info.scale,
        "store_code": model.info.store_code,
        "item_code": model.info.item_code,
        "price_ref": model.info.price_ref,
        "items": np.array(model.items),
        "holidays": np.array(sorted(model.holidays), dtype=str),
        "size": model.size,
        "correlation": model.correlation,
        "recalibrators": {
            str(h): r.to_state() for h, r in enumerate(model.recalibrators) if r is not None
        },
    }
    if model.stores is not None:
        state["stores"] = np.array(model.stores)
    return encode_state(state)


def from_bytes(
    blob: bytes, config: CountModelConfig, metrics: dict[str, Any] | None = None
) -> CountForecaster:
    import lightgbm as lgb

    state = decode_state(blob)
    booster = lgb.Booster(model_str=np.asarray(state["booster"], dtype=np.uint8).tobytes().decode())
    recal: list[IsotonicRecalibrator | None] = [None] * config.horizon
    for key, value in dict(state.get("recalibrators", {})).items():
        r = recalibrator_from_state(value)
        if isinstance(r, IsotonicRecalibrator):
            recal[int(key)] = r
    stores = state.get("stores")
    info = SeriesInfo(
        np.asarray(state["scale"], dtype=np.float64),
        np.asarray(state["store_code"], dtype=np.int64),
        np.asarray(state["item_code"], dtype=np.int64),
        np.asarray(state["price_ref"], dtype=np.float64),
    )
    return CountForecaster(
        config, booster, info, [int(i) for i in np.asarray(state["items"])],
        None if stores is None else [int(s) for s in np.asarray(stores)],
        frozenset(str(d) for d in np.asarray(state["holidays"])),
        np.asarray(state["size"], dtype=np.float64), recal,
        np.asarray(state["correlation"], dtype=np.float64), metrics or {},
    )  # fmt: skip


def save(model: CountForecaster, folder: Path) -> Path:
    """``demand-vN.npz`` and ``demand-vN.json`` (``"recipe": "count-gbm"``), next free ``N``."""
    folder.mkdir(parents=True, exist_ok=True)
    taken = [int(p.stem.split("-v")[1]) for p in folder.glob("demand-v*.npz")]
    path = folder / f"demand-v{max(taken, default=0) + 1}.npz"
    path.write_bytes(to_bytes(model))
    meta = {
        "version": int(path.stem.split("-v")[1]),
        "recipe": RECIPE,
        "config": asdict(model.config),
        "metrics": model.metrics,
        "caldec": __version__,
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    return path


def load(path: Path) -> CountForecaster:
    meta = json.loads(path.with_suffix(".json").read_text())
    return from_bytes(path.read_bytes(), CountModelConfig(**meta["config"]), meta["metrics"])
