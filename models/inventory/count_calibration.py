"""[ours] The count forecaster's calibration on its calibration days (the last 20% of the
training days, never trained on), in order: the level correction's guard (``count_level``),
the negative binomial's variance factors and constant sizes (maximum likelihood), then, for each
candidate distribution (``count_choice``), Algorithm 1's guarded recalibrators and the copula's
correlation; with ``distribution="auto"`` the planner's reward on the newest days picks one."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import minimize_scalar

from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_choice import DISTRIBUTIONS, Candidate, choose, played_series
from caldec.models.inventory.count_guard import guarded_recalibrators, newest_days
from caldec.models.inventory.count_level import level_check
from caldec.models.types import FloatArray

if TYPE_CHECKING:
    from caldec.models.inventory.count_forecaster import CountForecaster

Fitted = tuple[FloatArray, list[IsotonicRecalibrator | None], list[dict[str, Any]], FloatArray]


def _best_log(loss: Any, low: float, high: float) -> float:
    best = minimize_scalar(loss, bounds=(np.log(low), np.log(high)), method="bounded")
    return float(np.exp(best.x))


def fit_factor(y: FloatArray, mu: FloatArray, extra: FloatArray) -> float:
    """The factor on ``extra`` that maximises the negative binomial likelihood of ``y``."""
    return _best_log(
        lambda c: float(np.mean(nb.log_score(y, mu, nb.size_for(mu, np.exp(c) * extra)))),
        1e-4, 1e4,
    )  # fmt: skip


def fit_size(y: FloatArray, mu: FloatArray) -> float:
    """The one negative binomial size that maximises the likelihood of ``y`` under means
    ``mu``."""
    return _best_log(lambda r: float(np.mean(nb.log_score(y, mu, np.exp(r)))), 1e-2, 1e6)


def _through(pit: FloatArray, recalibrators: list[IsotonicRecalibrator | None]) -> FloatArray:
    out = pit.copy()
    for h, recal in enumerate(recalibrators):
        if recal is not None:
            out[:, h] = recal.transform(out[:, h])
    return out


def _fit(
    target: FloatArray, mu: FloatArray, size: FloatArray, days: Any, check: float, seed: Any
) -> Fitted:
    """One distribution's guarded recalibrators (on randomized PITs) and copula."""
    rng = np.random.default_rng(seed)
    recal, per_day = guarded_recalibrators(nb.randomized_pit(target, mu, size, rng), days, check)
    pit = _through(nb.randomized_pit(target, mu, size, rng), recal)
    return size, recal, per_day, nb.error_correlation(pit)


def _seed(config: Any, name: str) -> list[int]:
    """Each distribution's own generator, the same whether or not others are fit beside it
    (``negbin``'s is the one the forecaster used before the choice existed)."""
    return [config.seed, 1] + ([DISTRIBUTIONS.index(name)] if name != "negbin" else [])


def calibrate(
    model: CountForecaster,
    x: FloatArray,
    demand: FloatArray,
    days: np.ndarray[Any, Any],
    series: np.ndarray[Any, Any],
    level: FloatArray,
) -> tuple[FloatArray, FloatArray, list[dict[str, Any]]]:
    """Fit ``model``'s calibration (in place) on the calibration days' feature rows ``x`` with
    their ``demand``, order ``days`` and ``series`` (``count_features.rows``' layout) and each
    forecast's level factor ``level`` ``(n, 1)``; the forecasts' means and served sizes
    ``(n, H)`` and the served recalibrators' checks."""
    config, horizon = model.config, model.config.horizon
    raw = model.mean(x, series).reshape(-1, horizon)
    target, days_of = demand.reshape(-1, horizon), days.reshape(-1, horizon)[:, 0]
    check = level_check(raw, raw * level, target, days_of, config.check_fraction)
    model.metrics["level_check"] = check
    if not check["served"]:
        model.config = config = replace(config, level_window=0)
    mu = raw * level if check["served"] else raw
    extra = model.excess(x, series, mu.ravel()).reshape(-1, horizon)
    model.variance_factor = np.array(
        [fit_factor(target[:, h], mu[:, h], extra[:, h]) for h in range(horizon)]
    )
    model.constant_size = np.array([fit_size(target[:, h], mu[:, h]) for h in range(horizon)])
    sizes = {
        "negbin": nb.size_for(mu, extra * model.variance_factor[None, :]),
        "negbin-constant": np.broadcast_to(model.constant_size, mu.shape).copy(),
        "poisson": np.full(mu.shape, nb.POISSON),
    }
    names = DISTRIBUTIONS if config.distribution == "auto" else (config.distribution,)
    fitted = {
        name: _fit(target, mu, sizes[name], days_of, config.check_fraction, _seed(config, name))
        for name in names
    }
    chosen = names[0]
    if len(names) > 1:
        chosen, report = _choose(mu, target, days_of, fitted, model.info.scale, config)
        model.metrics["distribution_check"] = report
    model.config = replace(config, distribution=chosen)
    size, model.recalibrators, per_day, model.correlation = fitted[chosen]
    return mu, size, per_day


def _choose(
    mu: FloatArray,
    target: FloatArray,
    days_of: np.ndarray[Any, Any],
    fitted: dict[str, Fitted],
    scale: FloatArray,
    config: Any,
) -> tuple[str, dict[str, Any]]:
    """``count_choice.choose`` on the newest ``check_fraction`` of the calibration days, for
    at most ``count_choice.MAX_SERIES`` series."""
    newest = newest_days(days_of, config.check_fraction, "the distribution's choice")
    n_series = scale.size
    n_days = int(newest.sum()) // n_series
    keep = played_series(scale)

    def days_by_series(values: FloatArray) -> FloatArray:
        return np.asarray(values[newest].reshape(n_days, n_series, -1)[:, keep])

    candidates = {
        name: Candidate(days_by_series(size), recal, corr)
        for name, (size, recal, _, corr) in fitted.items()
    }
    return choose(days_by_series(mu), candidates, days_by_series(target)[..., 0], config.seed)
