"""The count forecaster: gradient-boosted trees (LightGBM, Poisson objective) on what a store
knows ahead, a negative binomial per day ahead, a guarded isotonic recalibrator and a Gaussian
copula across the days ahead.

[ours] The recipe behind most top M5 entries: one LightGBM model over every series and day
ahead (``models.inventory.count_features``), trained on the first 80% of the training days on
the Poisson deviance of the demand relative to each row's 28-day level (``model_inputs``:
trees cannot extrapolate, so a series that grows past its training range is forecast as a
multiple of where it is now), with the day of year as a feature only when the training days
span two years. On the last 20% (the calibration days, never trained on; ``count_calibration``),
in order:
0. each series' level correction (``count_level``: its recent demand over its recent day-0
   forecasts), served only if it lowers the error on the newest quarter of those days;
1. the negative binomial's variance: a second LightGBM model predicts each forecast's squared
   error (learnt out of sample on the fit days, ``_spread_model``), and a factor per day ahead
   scales it to the likelihood's maximum on the calibration days; beside it, one size per day
   ahead (``negbin-constant``) and the model's own Poisson;
2. for each of those distributions, an isotonic recalibrator per day ahead (the paper's
   Algorithm 1), fit on the randomized PITs of the older 75% of those days and *served only if
   it beats the identity* (eq. 2 on the newest 25%), and the correlation of the normal scores
   of the recalibrated PITs across the days ahead, which the planner's scenarios keep
   (``count_distribution.sample_paths``);
3. with ``distribution="auto"``, the one of the three the paper's planner earns most with on
   the newest 25% (``count_choice``) is served, and with ``scenarios="auto"`` its days ahead
   are drawn through the copula or independently, whichever of the two earns more there.
``uncalibrated`` forecasts are the model's own: Poisson, days independent.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.calibration.metrics import calibration_error
from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.errors import ModelInputError, NotFittedError
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_calibration import calibrate
from caldec.models.inventory.count_choice import DISTRIBUTIONS, SCENARIOS
from caldec.models.inventory.count_distribution import size_for
from caldec.models.inventory.count_features import CATEGORICAL, HISTORY, NAMES, SeriesInfo, rows
from caldec.models.inventory.count_level import level_factors
from caldec.models.inventory.features import item_scale
from caldec.models.inventory.forecaster import calendar_of, series_index_of
from caldec.models.inventory.planner import PlannerConfig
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
    check_fraction: float = 0.25  # newest share of the calibration days the guard judges on
    seed: int = 0
    threads: int = 2
    relative: bool = True  # [ours] sales and targets relative to the row's 28-day level
    # [ours] the day of year as a feature: None decides at training (True when the training days
    # span 730 days): trees cannot extrapolate a yearly cycle into months they have never seen
    yearly: bool | None = None
    # [ours] days the level correction (count_level) reads (0: none; the guard may set 0)
    level_window: int = 28
    level_prior_days: float = 7.0
    # [ours] the calibrated scenarios' distribution (``count_choice``): negbin, negbin-constant,
    # poisson, or auto (chosen at training by the planner's reward on held-out days)
    distribution: str = "auto"
    # [ours] the scenarios' days ahead: copula (the measured correlation of the errors),
    # independent, or auto (chosen with the distribution, ``count_choice``)
    scenarios: str = "auto"
    # [ours] the MPC search the held-out choices play (``count_choice``): the paper's random
    # shooting; ``combined`` (the server's) measured +0.3% on synthetic, within noise (docs)
    choice_optimizer: str = "random_shooting"


def config_from(stored: dict[str, Any]) -> CountModelConfig:
    """The configuration an artifact stored, read as it was trained: artifacts from before
    ``relative``, ``yearly``, ``level_window``, ``distribution``, ``scenarios`` or
    ``choice_optimizer`` lack them (off, on, 0, the negative binomial, the copula and random
    shooting)."""
    old = {
        "relative": False, "yearly": True, "level_window": 0, "distribution": "negbin",
        "scenarios": "copula", "choice_optimizer": "random_shooting",
    }  # fmt: skip
    return CountModelConfig(**{**old, **stored})


LEVEL_FLOOR = 0.25  # [ours] the smallest level (in series scales) a row is divided by
SALES = [NAMES.index(n) for n in NAMES[:8]]  # the lags and means that move with the level
YEARLY = [NAMES.index("doy_sin"), NAMES.index("doy_cos")]
YEARLY_SPAN = 730  # days of training a yearly feature needs


def model_inputs(x: FloatArray, config: CountModelConfig) -> tuple[FloatArray, FloatArray]:
    """``(inputs, level)`` of feature rows ``x``: with ``relative``, the sales columns divided by
    the row's level (its 28-day mean, at least ``LEVEL_FLOOR``) and the log level appended, so
    that trees, which cannot extrapolate, forecast a series that grows past its training range
    as a multiple of where it is now (else a level of 1); without ``yearly``, the day of year
    missing."""
    out = x.copy()
    if config.yearly is False:
        out[:, YEARLY] = np.nan
    if not config.relative:
        return out, np.ones(x.shape[0])
    level = np.maximum(x[:, NAMES.index("mean28")], LEVEL_FLOOR)
    out[:, SALES] = x[:, SALES] / level[:, None]
    return np.column_stack([out, np.log(level)]), level


@dataclass
class CountForecaster:
    """The fitted forecaster. ``spread`` predicts each row's expected squared (scaled) error;
    ``variance_factor[h]`` scales it to the negative binomial's variance on day ahead ``h``."""

    config: CountModelConfig
    booster: Any
    spread: Any
    info: SeriesInfo
    items: list[int]
    stores: list[int] | None
    holidays: frozenset[str]
    variance_factor: FloatArray
    recalibrators: list[IsotonicRecalibrator | None]
    correlation: FloatArray
    metrics: dict[str, Any] = field(default_factory=dict)
    recipe: str = RECIPE
    constant_size: FloatArray | None = None  # (H,): the negbin-constant distribution's sizes

    @property
    def calendar(self) -> Calendar:
        return calendar_of(self.metrics)

    def series_index(self) -> dict[tuple[str | None, str], int]:
        return series_index_of(self.items, self.stores)

    def _check(self) -> None:
        if self.booster is None:
            raise NotFittedError("the count forecaster is not fitted")

    def mean(self, x: FloatArray, series: np.ndarray[Any, Any]) -> FloatArray:
        """Unscaled forecast means of rows ``x`` of ``series`` (one per row)."""
        self._check()
        inputs, level = model_inputs(x, self.config)
        scaled = np.asarray(self.booster.predict(inputs, num_threads=1), dtype=np.float64)
        scaled = scaled * level
        return np.asarray(np.maximum(scaled * self.info.scale[series], 0.0), dtype=np.float64)

    def excess(self, x: FloatArray, series: np.ndarray[Any, Any], mu: FloatArray) -> FloatArray:
        """Each row's predicted variance beyond the Poisson's, before ``variance_factor``."""
        self._check()
        inputs, level = model_inputs(x, self.config)
        v = np.asarray(self.spread.predict(inputs, num_threads=1), dtype=np.float64)
        return np.asarray(np.maximum(v * (self.info.scale[series] * level) ** 2 - mu, 0.0))

    def forecast(
        self, x: FloatArray, series: np.ndarray[Any, Any], level: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """``(mean, size)`` per forecast and day ahead, each ``(n, H)``, of rows ``x`` laid out
        forecast by forecast (``count_features.rows``' order); ``level`` ``(n,)``: each
        forecast's level correction (``level_factors``), none without it."""
        h = self.config.horizon
        mu = self.mean(x, series)
        if level is not None:
            mu = mu * np.repeat(np.asarray(level, dtype=np.float64), h)
        means = mu.reshape(-1, h)
        if self.config.distribution == "poisson":
            return means, np.full(means.shape, nb.POISSON)
        if self.config.distribution == "negbin-constant":
            if self.constant_size is None:
                raise ModelInputError("a negbin-constant forecaster needs its constant sizes")
            return means, np.broadcast_to(self.constant_size, means.shape).copy()
        extra = self.excess(x, series, mu).reshape(-1, h) * self.variance_factor[None, :]
        return means, size_for(means, extra)

    def level_factors(
        self, panel: SalesPanel, known: KnownAhead, order_days: np.ndarray[Any, Any]
    ) -> FloatArray:
        """``(len(order_days), series)``: each series' level correction on each order day,
        from the panel's demand and this model's day-0 forecasts of the days before it."""
        days = np.asarray(order_days, dtype=np.int64)
        n, window = len(panel.items), self.config.level_window
        first = max(int(days.min()) - window, HISTORY) if days.size else HISTORY
        past = np.arange(first, max(int(days.max(initial=0)), first))
        if window == 0 or past.size == 0:
            return np.ones((days.size, n))
        x, _, _, k, _ = panel_rows(panel, known, self.info, past, 1)  # day-0 rows only
        day0 = self.mean(x, k).reshape(past.size, n)
        ends = np.clip(days - first, 0, past.size)
        return level_factors(day0, panel.demand[past], ends, window, self.config.level_prior_days)

    def paths(
        self,
        mu: FloatArray,
        size: FloatArray,
        n_samples: int,
        rng: np.random.Generator,
        calibrated: bool = True,
    ) -> FloatArray:
        """``(S, H)`` demand scenarios for one forecast's ``mu`` and ``size`` ``(H,)``."""
        if not calibrated:
            return nb.sample_paths(mu, nb.POISSON, n_samples, rng)
        return nb.sample_paths(mu, size, n_samples, rng, self.correlation, self.recalibrators)

    def pit(
        self, y: FloatArray, mu: FloatArray, size: FloatArray, rng: np.random.Generator, stage: str
    ) -> FloatArray:
        """Randomized PITs ``(n, H)`` at ``stage``: ``raw`` (Poisson), ``served`` (the served
        distribution, ``config.distribution``: ``size`` as ``forecast`` gives it) or
        ``recalibrated`` (that through the served recalibrators)."""
        p = nb.randomized_pit(y, mu, nb.POISSON if stage == "raw" else size, rng)
        return nb.recalibrated_pits(p, self.recalibrators) if stage == "recalibrated" else p


def _finite(value: float) -> float | None:
    return value if np.isfinite(value) else None


def _sizes(values: FloatArray | None) -> list[float | None] | None:
    return None if values is None else [_finite(float(v)) for v in values]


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
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a series without any price
            price_ref = np.nanmedian(np.where(train_days[:, None], known.price, np.nan), axis=0)
    return SeriesInfo(
        item_scale(panel.demand[train_days]),
        np.array([store_codes[s] for s in stores], dtype=np.int64),
        np.array([item_codes[i] for i in panel.items], dtype=np.int64),
        price_ref,
    )


def _params(config: CountModelConfig, objective: str) -> dict[str, Any]:
    return {
        "objective": objective,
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


def _train(x: FloatArray, y: FloatArray, config: CountModelConfig, objective: str) -> Any:
    import lightgbm as lgb

    names = list(NAMES) + ["log_level"] * (x.shape[1] - len(NAMES))
    data = lgb.Dataset(
        x, y, feature_name=names, categorical_feature=list(CATEGORICAL), free_raw_data=True
    )
    return lgb.train(_params(config, objective), data, num_boost_round=config.n_trees)


def _spread_model(
    x: FloatArray, y: FloatArray, t: np.ndarray[Any, Any], config: CountModelConfig
) -> Any:
    """[ours] The expected squared scaled error of each row, learnt out of sample: a mean model
    trained on the older half of the fit days predicts the newer half, and a second model
    (Tweedie objective) learns those squared errors from the same features."""
    days = np.unique(t)
    mid = days[days.size // 2]
    older = t < mid - config.horizon  # its targets end before the newer half starts
    newer = t >= mid
    first = _train(x[older], y[older], config, "poisson")
    error = (y[newer] - np.asarray(first.predict(x[newer], num_threads=config.threads))) ** 2
    return _train(x[newer], error, config, "tweedie")


def train_count_forecaster(
    panel: SalesPanel,
    known: KnownAhead,
    config: CountModelConfig = CountModelConfig(),
    calendar: Calendar = PAPER,
) -> CountForecaster:
    if config.distribution not in ("auto", *DISTRIBUTIONS):
        raise ModelInputError(
            f"distribution must be auto or one of {', '.join(DISTRIBUTIONS)}, "
            f"not {config.distribution!r}"
        )
    if config.scenarios not in ("auto", *SCENARIOS):
        raise ModelInputError(
            f"scenarios must be auto or one of {', '.join(SCENARIOS)}, not {config.scenarios!r}"
        )
    PlannerConfig(optimizer=config.choice_optimizer)  # type: ignore[arg-type]  # before training
    dates, horizon = panel.dates, config.horizon
    train_days = np.asarray(
        (dates >= pd.Timestamp(calendar.train_start)) & (dates <= pd.Timestamp(calendar.train_end))
    )
    if train_days.sum() < HISTORY + 4 * horizon + 20:
        raise ModelInputError("too few training days for the count forecaster")
    info = series_info(panel, known, train_days)
    idx = np.flatnonzero(train_days)
    first = max(int(idx[0]), HISTORY)
    last = int(idx[-1]) - horizon + 1  # every target inside the training range
    cut = int(idx[int(len(idx) * (1 - config.calibration_fraction))])
    fit_days = np.arange(first, cut - horizon + 1)
    cal_days = np.arange(cut, last + 1)
    if config.yearly is None:
        span = (dates[idx[-1]] - dates[idx[0]]).days + 1
        config = replace(config, yearly=bool(span >= YEARLY_SPAN))
    x, y, t, _, _ = panel_rows(panel, known, info, fit_days, horizon)
    x, level = model_inputs(x, config)
    y = y / level
    model = CountForecaster(
        config, _train(x, y, config, "poisson"), _spread_model(x, y, t, config), info,
        list(panel.items), list(panel.stores) if panel.stores is not None else None,
        known.holidays, np.ones(horizon), [None] * horizon, np.eye(horizon),
    )  # fmt: skip
    cx, cy, ct, ck, _ = panel_rows(panel, known, info, cal_days, horizon)
    level = model.level_factors(panel, known, cal_days).reshape(-1, 1)
    mu, size, per_day = calibrate(model, cx, cy * info.scale[ck], ct, ck, level)
    model.metrics = {
        **model.metrics,  # the level's and the distribution's checks
        "recipe": RECIPE,
        "by": "store" if panel.stores is not None else "item",
        "calendar": asdict(calendar),
        "n_train_rows": int(x.shape[0]),
        "n_calibration_forecasts": int(mu.shape[0]),
        "calibration_start": str(dates[cut].date()),
        "distribution": model.config.distribution,
        "variance_factor": model.variance_factor.tolist(),
        "constant_size": _sizes(model.constant_size),
        "median_negbin_size": [_finite(float(np.median(s))) for s in size.T],  # None: Poisson
        "recalibrator_check": per_day,
        "scenarios": model.config.scenarios,
        "features": [n for k, n in enumerate(NAMES) if config.yearly or k not in YEARLY]
        + ["log_level"] * config.relative,
    }
    test_days = np.flatnonzero(calendar.test_days(dates))
    test_days = test_days[(test_days >= HISTORY) & (test_days + horizon <= dates.size)]
    if test_days.size:
        model.metrics["test"] = evaluate(model, panel, known, test_days)
    return model


def _by_forecast(values: FloatArray, horizon: int) -> FloatArray:
    return values.reshape(-1, horizon)


def evaluate(
    model: CountForecaster, panel: SalesPanel, known: KnownAhead, order_days: np.ndarray[Any, Any]
) -> dict[str, Any]:
    """Held-out scores per day ahead: eq. 2 of the raw (Poisson), negative binomial and
    recalibrated forecasts, the share of demand above the 95% quantile, the mean log score."""
    horizon = model.config.horizon
    x, y, _, k, _ = panel_rows(panel, known, model.info, order_days, horizon)
    mu, size = model.forecast(x, k, model.level_factors(panel, known, order_days).ravel())
    target = _by_forecast(y * model.info.scale[k], horizon)
    rng = np.random.default_rng([model.config.seed, 2])
    out: dict[str, Any] = {"n": int(mu.shape[0])}
    for stage in ("raw", "served", "recalibrated"):
        pit = model.pit(target, mu, size, rng, stage)
        out[f"eq2_{stage}"] = [calibration_error(pit[:, h]) for h in range(horizon)]
        out[f"above_q95_{stage}"] = [float(np.mean(pit[:, h] > 0.95)) for h in range(horizon)]
        out[f"below_q05_{stage}"] = [float(np.mean(pit[:, h] < 0.05)) for h in range(horizon)]
    out["log_score_served"] = float(np.mean(nb.log_score(target, mu, size)))
    out["log_score_poisson"] = float(np.mean(nb.log_score(target, mu, nb.POISSON)))
    out["mae"] = float(np.mean(np.abs(target - mu)))
    rolling = _by_forecast(x[:, NAMES.index("mean7")] * model.info.scale[k], horizon)
    out["mae_rolling7"] = float(np.mean(np.abs(target - rolling)))
    return out
