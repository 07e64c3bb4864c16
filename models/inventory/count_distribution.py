"""Demand on non-negative integers: the negative binomial per day ahead, its randomized PIT and
log score, and joint scenarios over the days ahead (a Gaussian copula).

[ours] The count forecaster (``models.inventory.count_forecaster``) predicts a mean ``mu`` per day
ahead. Its demand distribution is the negative binomial with that mean and size ``r``
(variance ``mu + mu^2 / r``; ``r = inf`` is the Poisson). A discrete forecast's PIT ``F(y)`` is
not uniform even when it is calibrated, so calibration is measured on the *randomized* PIT
``F(y - 1) + v (F(y) - F(y - 1))``, ``v ~ U(0, 1)``, which is uniform exactly when the forecast is
calibrated (Czado, Gneiting and Held, 2009). Demands are rounded to whole units first.

A forecast that is off on one day is usually off on the next ones too. ``sample_paths`` keeps the
measured correlation ``C`` of the normal scores ``Phi^-1(PIT)`` across the days ahead: it draws
``z ~ N(0, C)``, maps ``u = Phi(z)`` through each day's recalibrator ``R_h^-1`` and then the
negative binomial's quantile function.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit
from numpy.typing import ArrayLike
from scipy.special import gammaln, ndtr, ndtri
from scipy.stats import nbinom, poisson

from caldec.models.calibration.recalibrators import Recalibrator
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray, IntArray
from caldec.models.validation import as_finite_array

POISSON = np.inf  # the size of a Poisson forecast
MIN_MEAN = 1e-6  # [ours] a zero mean is a point mass at 0: kept just above it


def _mean(mu: ArrayLike) -> FloatArray:
    m = as_finite_array(mu, "mean")
    if np.any(m < 0):
        raise ModelInputError("a demand mean must be non-negative")
    return np.maximum(m, MIN_MEAN)


def cdf(y: ArrayLike, mu: ArrayLike, size: ArrayLike) -> FloatArray:
    """``P(D <= y)`` elementwise (``size`` ``inf`` is the Poisson); ``y < 0`` gives 0.

    >>> round(float(cdf(0, 2.0, np.inf)), 4), round(float(cdf(0, 2.0, 1.0)), 4)
    (0.1353, 0.3333)
    """
    m, r = np.broadcast_arrays(_mean(mu), np.asarray(size, dtype=np.float64))
    k = np.floor(np.asarray(y, dtype=np.float64))
    k, m, r = np.broadcast_arrays(k, m, r)
    finite = np.isfinite(r)
    out = np.empty(k.shape)  # each element through its own distribution only
    out[~finite] = poisson.cdf(k[~finite], m[~finite])
    rf = r[finite]
    out[finite] = nbinom.cdf(k[finite], rf, rf / (rf + m[finite]))
    return np.asarray(np.where(k < 0, 0.0, out), dtype=np.float64)


def quantile(u: ArrayLike, mu: ArrayLike, size: ArrayLike) -> FloatArray:
    """The smallest ``y`` with ``P(D <= y) >= u``, elementwise.

    >>> quantile([0.1, 0.5, 0.9], 4.0, np.inf).tolist()
    [2.0, 4.0, 7.0]
    """
    q = np.clip(np.asarray(u, dtype=np.float64), 1e-9, 1 - 1e-9)
    q, m, r = np.broadcast_arrays(q, _mean(mu), np.asarray(size, dtype=np.float64))
    finite = np.isfinite(r)
    out = np.empty(q.shape)
    if np.any(~finite):
        out[~finite] = poisson.ppf(q[~finite], m[~finite])
    if np.any(finite):
        rf = r[finite]
        out[finite] = nbinom.ppf(q[finite], rf, rf / (rf + m[finite]))
    return np.asarray(np.maximum(out, 0.0), dtype=np.float64)


TABLE_CELLS_PER_DRAW = 2  # [ours] a row's CDF is tabulated only where it takes at most this many


@njit(cache=True)
def _first_at_least(table: FloatArray, starts: IntArray, q: FloatArray, out: FloatArray) -> None:
    """``out[d, s]``: the first cell of row ``d``'s cells ``table[starts[d]:starts[d + 1]]``
    (non-decreasing) that is at least ``q[d, s]``, or the row's length when none is."""
    for d in range(q.shape[0]):
        first, stop = starts[d], starts[d + 1]
        for s in range(q.shape[1]):
            lo, hi = first, stop
            while lo < hi:
                mid = (lo + hi) // 2
                if table[mid] < q[d, s]:
                    lo = mid + 1
                else:
                    hi = mid
            out[d, s] = lo - first


def quantiles_per_distribution(q: FloatArray, mu: FloatArray, size: FloatArray) -> FloatArray:
    """``quantile(q[d], mu[d], size[d])`` for each row ``d`` of ``q`` ``(D, S)``, ``mu`` and
    ``size`` ``(D,)``: the same answers, faster where a row holds many draws.

    [ours] A row's answers lie between the quantiles of its smallest and its largest draw, so
    its CDF is tabulated on that range once and each draw found in it by bisection (the smallest
    ``k`` with ``F(k) >= q``, as ``quantile``); a row whose range is wider than
    ``TABLE_CELLS_PER_DRAW`` cells per draw keeps ``quantile``."""
    q = np.clip(np.asarray(q, dtype=np.float64), 1e-9, 1 - 1e-9)
    m, r = _mean(mu).ravel(), np.asarray(size, dtype=np.float64).ravel()
    if q.size == 0:
        return np.zeros(q.shape)
    ends = quantile(np.stack([q.min(axis=1), q.max(axis=1)], axis=1), m[:, None], r[:, None])
    width = ends[:, 1] - ends[:, 0] + 1
    table = (width >= 1) & (width <= TABLE_CELLS_PER_DRAW * q.shape[1])
    out = np.empty(q.shape)
    if np.any(~table):
        out[~table] = quantile(q[~table], m[~table, None], r[~table, None])
    if np.any(table):
        lo, n = ends[table, 0], width[table].astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(n)])
        row = np.repeat(np.arange(n.size), n)
        k = lo[row] + (np.arange(starts[-1]) - starts[row])
        cells = cdf(k, m[table][row], r[table][row])
        found = np.empty(q[table].shape)
        _first_at_least(cells, starts, q[table], found)
        out[table] = np.minimum(lo[:, None] + found, ends[table, 1:])
    return out


def randomized_pit(
    y: ArrayLike, mu: ArrayLike, size: ArrayLike, rng: np.random.Generator
) -> FloatArray:
    """``F(y - 1) + v (F(y) - F(y - 1))`` with ``v`` uniform from ``rng``; ``y`` rounded."""
    k = np.round(as_finite_array(y, "demand"))
    upper = cdf(k, mu, size)
    lower = cdf(k - 1, mu, size)
    v = rng.uniform(size=upper.shape)
    return np.asarray(np.clip(lower + v * (upper - lower), 0.0, 1.0), dtype=np.float64)


def recalibrated_pits(pit: FloatArray, recalibrators: Sequence[Recalibrator | None]) -> FloatArray:
    """PITs ``(n, H)`` through each day ahead's recalibrator (``None``: that day as it is)."""
    out = np.array(pit, dtype=np.float64)
    for h, recal in enumerate(recalibrators):
        if recal is not None:
            out[:, h] = recal.transform(out[:, h])
    return out


def log_score(y: ArrayLike, mu: ArrayLike, size: ArrayLike) -> FloatArray:
    """``-log P(D = y)`` elementwise (lower is better), ``y`` rounded."""
    k = np.round(as_finite_array(y, "demand"))
    m, r = np.broadcast_arrays(_mean(mu), np.asarray(size, dtype=np.float64))
    k, m, r = np.broadcast_arrays(k, m, r)
    pois = -(k * np.log(m) - m - gammaln(k + 1))
    rf = np.where(np.isfinite(r), r, 1.0)
    nb = -(
        gammaln(k + rf)
        - gammaln(rf)
        - gammaln(k + 1)
        + rf * np.log(rf / (rf + m))
        + k * np.log(m / (rf + m))
    )
    return np.asarray(np.where(np.isfinite(r), nb, pois), dtype=np.float64)


def size_for(mu: FloatArray, extra: FloatArray) -> FloatArray:
    """The negative binomial size with variance ``mu + extra`` (``inf``: no extra variance)."""
    with np.errstate(divide="ignore"):
        size = np.where(extra > 1e-9 * np.maximum(mu, 1e-9), mu * mu / extra, POISSON)
    return np.asarray(np.maximum(size, 1e-3), dtype=np.float64)


def normal_scores(pit: ArrayLike) -> FloatArray:
    """``Phi^-1(p)``, clipped to ``[1e-6, 1 - 1e-6]`` first."""
    return np.asarray(ndtri(np.clip(np.asarray(pit, dtype=np.float64), 1e-6, 1 - 1e-6)))


def error_correlation(pit: ArrayLike) -> FloatArray:
    """The ``(H, H)`` correlation of the normal scores of ``(n, H)`` PIT values (rows: one
    forecast's days ahead), made positive definite."""
    p = as_finite_array(pit, "pit", ndim=2)
    if p.shape[0] < 3:
        return np.eye(p.shape[1])
    corr = np.corrcoef(normal_scores(p), rowvar=False)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    values, vectors = np.linalg.eigh(corr)
    fixed = vectors @ np.diag(np.maximum(values, 1e-6)) @ vectors.T
    d = np.sqrt(np.diag(fixed))
    return np.asarray(fixed / np.outer(d, d), dtype=np.float64)


def copula_uniforms(
    n_samples: int, horizon: int, rng: np.random.Generator, correlation: ArrayLike | None = None
) -> FloatArray:
    """``(S, H)`` uniforms, jointly the Gaussian copula of ``correlation`` (independent days
    without it): ``Phi(z)``, ``z ~ N(0, C)``."""
    z = rng.standard_normal((n_samples, horizon))
    if correlation is not None:
        c = as_finite_array(correlation, "correlation", ndim=2)
        if c.shape != (horizon, horizon):
            raise ModelInputError(f"correlation must be ({horizon}, {horizon})")
        z = z @ np.linalg.cholesky(c).T
    return np.asarray(ndtr(z), dtype=np.float64)


def recalibrated_quantiles(
    u: FloatArray,
    mu: ArrayLike,
    size: ArrayLike,
    recalibrators: Sequence[Recalibrator | None] | None = None,
) -> FloatArray:
    """Whole-unit demands ``F_h^-1(R_h^-1(u))`` of uniforms ``u`` ``(..., S, H)`` under means
    and sizes ``(..., H)`` (many forecasts at once: one call per day ahead)."""
    u = np.array(u, dtype=np.float64, ndmin=2)  # a 1-D u is one draw
    m = _mean(as_finite_array(mu, "mean"))
    n_samples, horizon = u.shape[-2], np.broadcast_shapes(u.shape[-1:], m.shape[-1:])[0]
    lead = np.broadcast_shapes(u.shape[:-2], m.shape[:-1])
    m = np.broadcast_to(m, lead + (horizon,))
    r = np.broadcast_to(np.asarray(size, dtype=np.float64), m.shape)
    u = np.array(np.broadcast_to(u, lead + (n_samples, horizon)))
    if recalibrators is not None:
        if len(recalibrators) != horizon:
            raise ModelInputError("one recalibrator (or None) per day ahead")
        for h, recal in enumerate(recalibrators):
            if recal is not None:
                u[..., h] = recal.inverse(u[..., h].ravel()).reshape(u[..., h].shape)
    rows = np.moveaxis(u, -2, -1).reshape(m.size, n_samples)  # a row per forecast and day
    flat = quantiles_per_distribution(rows, m.ravel(), r.ravel())
    return np.moveaxis(flat.reshape(lead + (horizon, n_samples)), -1, -2)


def sample_paths(
    mu: ArrayLike,
    size: ArrayLike,
    n_samples: int,
    rng: np.random.Generator,
    correlation: ArrayLike | None = None,
    recalibrators: Sequence[Recalibrator | None] | None = None,
) -> FloatArray:
    """``(S, H)`` whole-unit demand paths over the days ahead: marginally the negative binomial
    of each day (through its recalibrator when given), jointly the Gaussian copula of
    ``correlation`` (independent days without it)."""
    m = _mean(as_finite_array(mu, "mean", ndim=1))
    u = copula_uniforms(n_samples, m.size, rng, correlation)
    return recalibrated_quantiles(u, m, size, recalibrators)


def moments(mu: ArrayLike, size: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Mean and standard deviation of the negative binomial (before recalibration)."""
    m = _mean(mu)
    r = np.asarray(size, dtype=np.float64)
    var = m + np.where(np.isfinite(r), m * m / np.where(np.isfinite(r), r, 1.0), 0.0)
    return m, np.sqrt(var)
