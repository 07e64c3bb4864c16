"""Calibration diagnostics of probabilistic forecasts (paper section 4, eq. 2).

A forecaster that outputs CDFs ``F_t`` is calibrated when the probability integral transform
(PIT) values ``p_t = F_t(y_t)`` are uniform on [0, 1]. Every metric here takes PIT values, or
the Gaussian forecast ``(y_pred, y_std, y_true)`` in that argument order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import ndtr

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array, check_probabilities

DEFAULT_THRESHOLDS = 20


def gaussian_pit(y_pred: ArrayLike, y_std: ArrayLike, y_true: ArrayLike) -> FloatArray:
    """PIT values ``Phi((y_true - y_pred) / y_std)`` of Gaussian forecasts, elementwise over
    arrays of one shape (one value per forecast, or ``(n, D)`` per output dimension).

    A zero ``y_std`` is a point forecast: its PIT is 0, 0.5 or 1.

    >>> gaussian_pit([0.0], [1.0], [0.0]).tolist()
    [0.5]
    """
    mu = as_finite_array(y_pred, "y_pred")
    sd = as_finite_array(y_std, "y_std")
    y = as_finite_array(y_true, "y_true")
    if not mu.shape == sd.shape == y.shape:
        raise ModelInputError("y_pred, y_std and y_true must have the same shape")
    if np.any(sd < 0):
        raise ModelInputError("y_std must be non-negative")
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (y - mu) / sd
    point = np.where(y > mu, np.inf, np.where(y < mu, -np.inf, 0.0))
    z = np.where(sd > 0, z, point)
    return np.asarray(ndtr(z), dtype=np.float64)


def _pit(pit: ArrayLike) -> FloatArray:
    p = as_finite_array(pit, "pit", ndim=1)
    if p.size == 0:
        raise ModelInputError("pit must not be empty")
    return check_probabilities(p, "pit")


def empirical_cdf(pit: ArrayLike) -> FloatArray:
    """``P_hat(p_t) = |{s : p_s <= p_t}| / T`` for every PIT value (Kuleshov et al., 2018).

    >>> empirical_cdf([0.2, 0.8, 0.5]).tolist()
    [0.3333333333333333, 1.0, 0.6666666666666666]
    """
    p = _pit(pit)
    ordered = np.sort(p)
    return np.searchsorted(ordered, p, side="right") / p.size


def thresholds(n_thresholds: int = DEFAULT_THRESHOLDS) -> FloatArray:
    """The ``m`` evenly spaced thresholds ``p_j = j / (m + 1)``, ``j = 1..m``."""
    if n_thresholds < 1:
        raise ModelInputError("n_thresholds must be at least 1")
    return np.arange(1, n_thresholds + 1) / (n_thresholds + 1)


def reliability_curve(
    pit: ArrayLike, n_thresholds: int = DEFAULT_THRESHOLDS
) -> tuple[FloatArray, FloatArray]:
    """Points ``(p_j, p_hat_j)`` with ``p_hat_j = |{t : p_t <= p_j}| / N`` (paper section 4)."""
    p = _pit(pit)
    levels = thresholds(n_thresholds)
    observed = np.searchsorted(np.sort(p), levels, side="right") / p.size
    return levels, observed


def calibration_error(pit: ArrayLike, n_thresholds: int = DEFAULT_THRESHOLDS) -> float:
    """``cal = sum_j (p_hat_j - p_j)^2`` over ``m`` thresholds (paper eq. 2).

    >>> round(calibration_error(np.linspace(0.0, 1.0, 1001)), 4)
    0.0
    """
    levels, observed = reliability_curve(pit, n_thresholds)
    return float(np.sum((observed - levels) ** 2))


def gaussian_calibration_error(
    y_pred: ArrayLike,
    y_std: ArrayLike,
    y_true: ArrayLike,
    n_thresholds: int = DEFAULT_THRESHOLDS,
) -> float:
    """``calibration_error`` of the PIT values of Gaussian forecasts."""
    return calibration_error(gaussian_pit(y_pred, y_std, y_true), n_thresholds)


def pit_histogram(pit: ArrayLike, n_bins: int = 10) -> tuple[FloatArray, FloatArray]:
    """Density histogram of PIT values on [0, 1]: flat at 1 when calibrated.

    Returns ``(bin_edges, density)``.
    """
    p = _pit(pit)
    if n_bins < 1:
        raise ModelInputError("n_bins must be at least 1")
    density, edges = np.histogram(p, bins=n_bins, range=(0.0, 1.0), density=True)
    return edges.astype(np.float64), density.astype(np.float64)


def sharpness(y_std: ArrayLike) -> float:
    """Mean predictive variance ``mean(y_std^2)``: lower is sharper."""
    sd = as_finite_array(y_std, "y_std", ndim=1)
    if sd.size == 0:
        raise ModelInputError("y_std must not be empty")
    return float(np.mean(sd**2))


def brier_reliability(y_prob: ArrayLike, y_true: ArrayLike, n_bins: int = 10) -> float:
    """The reliability (calibration) term of the Brier score's decomposition (Murphy, 1973):
    ``sum_b (n_b / N) (mean p_b - mean y_b)^2`` over ``n_bins`` equal-width bins of the forecast
    probability ``p``. Zero for a calibrated forecaster of 0/1 outcomes.

    >>> round(brier_reliability([0.2] * 10, [0] * 8 + [1] * 2), 12)
    0.0
    """
    p = check_probabilities(as_finite_array(y_prob, "y_prob", ndim=1), "y_prob")
    y = as_finite_array(y_true, "y_true", ndim=1)
    if p.shape != y.shape or p.size == 0:
        raise ModelInputError("y_prob and y_true must be non-empty and of the same shape")
    if n_bins < 1:
        raise ModelInputError("n_bins must be at least 1")
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    gap = np.bincount(bins, weights=p - y, minlength=n_bins)
    used = count > 0
    return float(np.sum(gap[used] ** 2 / count[used]) / p.size)


def binned_reliability(
    y_prob: ArrayLike, y_true: ArrayLike, n_bins: int = 10
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per used bin of ``[0, 1]``: the mean forecast probability, the observed frequency of
    ``y = 1`` and the count (the reliability diagram that ``brier_reliability`` sums up).

    >>> mean, freq, n = binned_reliability([0.25] * 8, [0] * 6 + [1] * 2)
    >>> mean.tolist(), freq.tolist(), n.tolist()
    ([0.25], [0.25], [8.0])
    """
    p = check_probabilities(as_finite_array(y_prob, "y_prob", ndim=1), "y_prob")
    y = as_finite_array(y_true, "y_true", ndim=1)
    if p.shape != y.shape or p.size == 0 or n_bins < 1:
        raise ModelInputError("y_prob and y_true must be non-empty and of the same shape")
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    used = count > 0
    mean = np.bincount(bins, weights=p, minlength=n_bins)[used] / count[used]
    freq = np.bincount(bins, weights=y, minlength=n_bins)[used] / count[used]
    return mean, freq, count[used]


def bernoulli_pit(y_prob: ArrayLike, y_true: ArrayLike, u: ArrayLike) -> FloatArray:
    """Randomised PIT values of Bernoulli forecasts: ``u (1 - p)`` for ``y = 0`` and
    ``1 - p + u p`` for ``y = 1``, with ``u ~ U(0, 1)`` given. They are uniform exactly when the
    forecasts are calibrated, so eq. 2 applies to 0/1 outcomes too (Czado et al., 2009).

    >>> bernoulli_pit([0.5, 0.5], [0.0, 1.0], [0.5, 0.5]).tolist()
    [0.25, 0.75]
    """
    p = check_probabilities(as_finite_array(y_prob, "y_prob", ndim=1), "y_prob")
    y = as_finite_array(y_true, "y_true", ndim=1)
    draw = check_probabilities(as_finite_array(u, "u", ndim=1), "u")
    if not p.shape == y.shape == draw.shape:
        raise ModelInputError("y_prob, y_true and u must have the same shape")
    return np.where(y > 0.5, 1.0 - p + draw * p, draw * (1.0 - p))
