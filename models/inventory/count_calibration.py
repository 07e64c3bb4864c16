"""[ours] The count forecaster's calibration on its calibration days (the last 20% of the
training days, never trained on), in order: the level correction's guard (``count_level``),
the negative binomial's variance factors and constant sizes (maximum likelihood), then, for each
candidate distribution (``count_choice``), Algorithm 1's guarded recalibrators and the copula's
correlation; with ``distribution="auto"`` the planner's reward on the newest days picks one,
and with ``scenarios="auto"`` whether its days ahead are drawn through the copula or
independently, every candidate fit for that on the older days only; the one picked is then
fit on all."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import minimize_scalar

from caldec.models.calibration.recalibrators import IsotonicRecalibrator
from caldec.models.inventory import count_distribution as nb
from caldec.models.inventory.count_choice import (
    DISTRIBUTIONS,
    SCENARIOS,
    Candidate,
    choose,
    planner_reward,
    played_series,
)
from caldec.models.inventory.count_guard import guarded_recalibrators, newest_days
from caldec.models.inventory.count_level import level_check
from caldec.models.inventory.planner import PlannerConfig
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


def _fit(
    target: FloatArray, mu: FloatArray, size: FloatArray, days: Any, check: float, seed: Any
) -> Fitted:
    """One distribution's guarded recalibrators (on randomized PITs) and copula."""
    rng = np.random.default_rng(seed)
    recal, per_day = guarded_recalibrators(nb.randomized_pit(target, mu, size, rng), days, check)
    pit = nb.recalibrated_pits(nb.randomized_pit(target, mu, size, rng), recal)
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
    names = DISTRIBUTIONS if config.distribution == "auto" else (config.distribution,)
    scenarios = SCENARIOS if config.scenarios == "auto" else (config.scenarios,)
    chosen, scenario = names[0], scenarios[0]
    if len(names) > 1 or len(scenarios) > 1:
        chosen, scenario, model.metrics["distribution_check"] = _choose(
            names, scenarios, mu, extra, target, days_of, model.info.scale, config
        )
    model.variance_factor, model.constant_size = _parameters(target, mu, extra)
    size = _sizes(mu, extra, model.variance_factor, model.constant_size)[chosen]
    fitted = _fit(target, mu, size, days_of, config.check_fraction, _seed(config, chosen))
    model.config = replace(config, distribution=chosen, scenarios=scenario)
    _, model.recalibrators, per_day, measured = fitted
    model.metrics["error_correlation"] = measured.tolist()  # reported whichever is served
    model.correlation = measured if scenario == "copula" else np.eye(horizon)
    return mu, size, per_day


def _parameters(
    target: FloatArray, mu: FloatArray, extra: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The variance factor and the constant size per day ahead (maximum likelihood)."""
    horizon = mu.shape[1]
    factor = [fit_factor(target[:, h], mu[:, h], extra[:, h]) for h in range(horizon)]
    constant = [fit_size(target[:, h], mu[:, h]) for h in range(horizon)]
    return np.array(factor), np.array(constant)


def _sizes(
    mu: FloatArray, extra: FloatArray, factor: FloatArray, constant: FloatArray
) -> dict[str, FloatArray]:
    """Every distribution's sizes ``(n, H)`` for means ``mu`` and excess variances ``extra``."""
    return {
        "negbin": nb.size_for(mu, extra * factor[None, :]),
        "negbin-constant": np.broadcast_to(constant, mu.shape).copy(),
        "poisson": np.full(mu.shape, nb.POISSON),
    }


def by_day_and_series(
    values: FloatArray, rows: np.ndarray[Any, Any], n_series: int, keep: np.ndarray[Any, Any]
) -> FloatArray:
    """Forecast rows ``values`` ``(n, H)`` (``count_features.rows``' layout: order day by
    order day, every series in each) on the order days of mask ``rows``, as ``(days, series
    kept, H)``."""
    chosen = values[rows]
    return np.asarray(chosen.reshape(chosen.shape[0] // n_series, n_series, -1)[:, keep])


def _choose(
    names: tuple[str, ...],
    scenarios: tuple[str, ...],
    mu: FloatArray,
    extra: FloatArray,
    target: FloatArray,
    days_of: np.ndarray[Any, Any],
    scale: FloatArray,
    config: Any,
) -> tuple[str, str, dict[str, Any]]:
    """``count_choice.choose`` on the newest ``check_fraction`` of the calibration days, for
    at most ``count_choice.MAX_SERIES`` series, with every candidate fit on the older days
    only: its variance factor or size, its recalibrators (guarded within those days) and its
    copula. First the distribution (every candidate's days ahead drawn as ``scenarios`` fixes
    them, or through the copula when both are to be chosen), then, for the one chosen, the
    days ahead; the report keeps every reward."""
    newest = newest_days(days_of, config.check_fraction, "the distribution's choice")
    older = ~newest
    sizes = _sizes(mu, extra, *_parameters(target[older], mu[older], extra[older]))
    keep = played_series(scale)

    def held_out(values: FloatArray) -> FloatArray:
        return by_day_and_series(values, newest, scale.size, keep)

    def candidate(name: str) -> Candidate:
        _, recal, _, corr = _fit(
            target[older], mu[older], sizes[name][older], days_of[older],
            config.check_fraction, _seed(config, name),
        )  # fmt: skip
        return Candidate(held_out(sizes[name]), recal, corr)

    planner = PlannerConfig(horizon=config.horizon, optimizer=config.choice_optimizer)
    mu_out, demand = held_out(mu), held_out(target)[..., 0]
    first = scenarios[0]  # a fixed value, or the copula (SCENARIOS[0]) when both are played
    fitted = {name: candidate(name) for name in names}
    chosen, report = choose(
        mu_out, {n: c.drawn(first) for n, c in fitted.items()}, demand, config.seed, planner
    )
    report["played_with"] = first  # the days ahead the distributions were played with
    report["optimizer"] = planner.optimizer  # the search they were played with
    if len(scenarios) == 1:
        return chosen, first, report
    played = {first: report["rewards"][chosen]}
    for other in scenarios:
        if other not in played:
            played[other] = planner_reward(
                mu_out, fitted[chosen].drawn(other), demand, config.seed, config=planner
            )
    scenario = max(played, key=lambda k: played[k])  # the first of equals: the copula
    report["scenarios"] = {"chosen": scenario, "rewards": played}
    return chosen, scenario, report
