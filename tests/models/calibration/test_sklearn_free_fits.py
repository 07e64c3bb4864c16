"""The numpy isotonic and logistic fits give scikit-learn's answers (the service no longer
imports scikit-learn; the benchmark extra still installs it, so the comparison runs here)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logit

from caldec.models.calibration.isotonic import isotonic_knots, pool_adjacent_violators
from caldec.models.calibration.logistic import fit_logistic
from caldec.models.errors import ModelInputError

# the `bench` extra (make test installs every extra; required there)
sklearn = pytest.importorskip("sklearn", reason="scikit-learn comes with the bench extra")
from sklearn.isotonic import IsotonicRegression  # noqa: E402
from sklearn.linear_model import LogisticRegression  # noqa: E402


@pytest.mark.parametrize("seed", range(40))
def test_isotonic_knots_are_scikit_learns(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 500))
    # ties (a coarse grid) in every third case, 0/1 outcomes in every second
    x = rng.integers(0, 25, n) / 25.0 if seed % 3 == 0 else rng.random(n)
    y = (rng.random(n) < x).astype(float) if seed % 2 else rng.random(n) * 1.4 - 0.2
    iso = IsotonicRegression(y_min=0.0, y_max=1.0, increasing=True, out_of_bounds="clip")
    iso.fit(x, y)
    kx, ky = isotonic_knots(x, y, y_min=0.0, y_max=1.0)
    # the same fit everywhere; the knots may differ only by ones that change nothing (two
    # blocks whose means differ in the last bit are two knots in one and one in the other)
    assert abs(kx.size - iso.X_thresholds_.size) <= 4
    assert set(kx.tolist()) <= set(x.tolist())
    grid = np.concatenate([np.linspace(-0.1, 1.1, 301), x])
    np.testing.assert_allclose(np.interp(grid, kx, ky), iso.predict(grid), atol=1e-12)


def test_pool_adjacent_violators_is_monotone_and_keeps_the_weighted_mean() -> None:
    rng = np.random.default_rng(7)
    y, w = rng.normal(size=1000), rng.random(1000) + 0.1
    fit = pool_adjacent_violators(y, w)
    assert np.all(np.diff(fit) >= 0)
    assert np.isclose(np.dot(fit, w), np.dot(y, w))


@pytest.mark.parametrize("seed", range(30))
def test_logistic_fit_is_scikit_learns(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(10, 3000))
    p = np.clip(rng.random(n), 1e-4, 1 - 1e-4)
    slope, shift = rng.normal(1.0, 0.7), rng.normal(0.0, 1.0)
    y = (rng.random(n) < 1 / (1 + np.exp(-(slope * logit(p) + shift)))).astype(float)
    if seed % 10 == 0:
        y = (p > 0.5).astype(float)  # separable: only the penalty keeps the fit finite
    if np.unique(y).size < 2:
        y[0] = 1.0 - y[0]
    model = LogisticRegression(C=1e4, tol=1e-12, max_iter=100_000).fit(
        logit(p).reshape(-1, 1), y.astype(int)
    )
    w, c = fit_logistic(logit(p), y, regularization=1e4)
    scale = max(1.0, abs(w))
    assert abs(w - model.coef_[0, 0]) <= 1e-5 * scale
    assert abs(c - model.intercept_[0]) <= 1e-5 * scale


def test_logistic_fit_refuses_one_outcome_only() -> None:
    with pytest.raises(ModelInputError, match="both kinds"):
        fit_logistic(np.array([0.1, 0.2]), np.array([1.0, 1.0]), regularization=1e4)
