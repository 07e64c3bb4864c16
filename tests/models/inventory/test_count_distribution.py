"""The negative binomial demand distribution: a well-specified forecast looks calibrated, a
Poisson one of over-dispersed data does not, and the copula keeps the correlation it is given."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import nbinom, spearmanr

from caldec.models.calibration.metrics import calibration_error
from caldec.models.inventory import count_distribution as nb


def _draws(mu: np.ndarray, r: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.negative_binomial(r, r / (r + mu)).astype(np.float64)


def test_true_negative_binomial_has_uniform_randomized_pit() -> None:
    mu = np.random.default_rng(1).lognormal(1.0, 1.0, 20_000)
    y = _draws(mu, 3.0)
    pit = nb.randomized_pit(y, mu, 3.0, np.random.default_rng(2))
    assert calibration_error(pit) < 0.002
    assert abs(np.mean(pit > 0.95) - 0.05) < 0.006


def test_poisson_forecast_of_overdispersed_demand_is_miscalibrated() -> None:
    mu = np.full(20_000, 20.0)
    y = _draws(mu, 2.0)
    pit = nb.randomized_pit(y, mu, nb.POISSON, np.random.default_rng(2))
    assert calibration_error(pit) > 0.2
    assert np.mean(pit > 0.95) > 0.2  # far more demand above its 95% quantile than 5%


def test_quantile_inverts_the_cdf() -> None:
    u = np.linspace(0.001, 0.999, 101)
    for mu, r in ((0.3, 1.0), (4.0, 2.5), (800.0, 5.0), (12.0, np.inf)):
        q = nb.quantile(u, mu, r)
        assert np.all(nb.cdf(q, mu, r) >= u - 1e-12)
        assert np.all(nb.cdf(q - 1, mu, r) < u)


def test_log_score_is_the_negative_log_pmf() -> None:
    y, mu, r = np.array([0.0, 3.0, 40.0]), np.array([2.0, 2.0, 30.0]), 1.7
    expected = -nbinom.logpmf(y, r, r / (r + mu))
    np.testing.assert_allclose(nb.log_score(y, mu, r), expected, rtol=1e-10)


def test_copula_paths_keep_the_correlation_and_the_marginals() -> None:
    corr = np.array([[1.0, 0.7, 0.5], [0.7, 1.0, 0.7], [0.5, 0.7, 1.0]])
    mu = np.array([30.0, 40.0, 50.0])
    paths = nb.sample_paths(mu, 4.0, 40_000, np.random.default_rng(5), corr)
    rho = spearmanr(paths).statistic
    assert rho[0, 1] == pytest.approx(0.68, abs=0.04)  # a Spearman rho a little under Pearson's
    np.testing.assert_allclose(paths.mean(axis=0), mu, rtol=0.02)
    np.testing.assert_allclose(paths.var(axis=0), mu + mu**2 / 4.0, rtol=0.05)
    independent = nb.sample_paths(mu, 4.0, 40_000, np.random.default_rng(5))
    assert abs(spearmanr(independent).statistic[0, 1]) < 0.03


def test_error_correlation_recovers_a_known_correlation() -> None:
    rng = np.random.default_rng(6)
    z = rng.multivariate_normal([0, 0], [[1, 0.6], [0.6, 1]], size=20_000)
    from scipy.special import ndtr

    assert nb.error_correlation(ndtr(z))[0, 1] == pytest.approx(0.6, abs=0.02)


def test_same_seed_same_paths() -> None:
    a = nb.sample_paths([5.0, 6.0], 2.0, 50, np.random.default_rng(9), np.eye(2))
    b = nb.sample_paths([5.0, 6.0], 2.0, 50, np.random.default_rng(9), np.eye(2))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("s", [1, 3, 300])
def test_tabulated_quantiles_equal_scipys_to_the_unit(seed: int, s: int) -> None:
    rng = np.random.default_rng(seed)
    n, h = 60, 5
    mu = np.exp(rng.uniform(np.log(1e-7), np.log(5e4), (n, h)))  # point mass to huge
    size = np.exp(rng.uniform(np.log(1e-3), np.log(1e4), (n, h)))  # very wide to near-Poisson
    size[rng.uniform(size=(n, h)) < 0.3] = nb.POISSON
    u = rng.uniform(size=(n, s, h))
    u[: n // 4, :, 0] = rng.choice([0.0, 1.0, 1e-12, 1 - 1e-12], size=(n // 4, s))
    rows = np.moveaxis(u, -2, -1).reshape(-1, s)
    width = np.ptp(nb.quantile(np.stack([rows.min(1), rows.max(1)], 1), mu.reshape(-1, 1),
                               size.reshape(-1, 1)), axis=1)  # fmt: skip
    tabulated = width < nb.TABLE_CELLS_PER_DRAW * s
    assert tabulated.any() and ((~tabulated).any() or s == 1)  # both ways (one draw: a table)
    expected = nb.quantile(u, mu[:, None, :], size[:, None, :])
    np.testing.assert_array_equal(nb.recalibrated_quantiles(u, mu, size), expected)


def test_recalibrated_quantiles_keep_the_shapes_scipys_took() -> None:
    mu, size = np.array([1.0, 5.0, 50.0]), np.array([2.0, np.inf, 3.0])
    assert nb.recalibrated_quantiles(np.zeros((0, 3)), mu, size).shape == (0, 3)  # no draws
    one_day = np.random.default_rng(1).uniform(size=(4, 1))  # one column for every day
    expected = nb.quantile(np.broadcast_to(one_day, (4, 3)), mu, size)
    np.testing.assert_array_equal(nb.recalibrated_quantiles(one_day, mu, size), expected)
    np.testing.assert_array_equal(
        nb.recalibrated_quantiles(np.full(3, 0.5), mu, size), nb.quantile([[0.5] * 3], mu, size)
    )


def test_recalibrated_quantiles_broadcast_one_forecast_over_many_draws() -> None:
    u = np.random.default_rng(0).uniform(size=(2, 300, 3))
    mu, size = np.array([4.0, 40.0, 400.0]), np.array([2.0, np.inf, 20.0])
    expected = nb.quantile(u, mu, size)
    np.testing.assert_array_equal(nb.recalibrated_quantiles(u, mu, size), expected)
