"""The compiled inner loops of ``models.bandits.exploration``: a ``softmax`` pick and a
``thompson`` pick (the played draw and the exact probability of every arm), each one call per
decision. For the 10 arms of docs/load a chain of small numpy calls cost more than the maths
(numpy's per-call overhead is about a microsecond here); one compiled call costs a few.
numba comes with the ``fast`` extra; without it the same functions run as plain Python, with
the same answers and slower (README, "Install").

Both follow the numpy code they replace: the same uniform picks the same ``softmax`` arm (the
first whose cumulative weight exceeds it), and a draw interpolates its arm's map on
``Z_GRID`` with ``np.interp``'s formula, so it is the draw ``thompson_draws`` gives for the same
standard normals.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from caldec.models.types import FloatArray

try:
    from numba import njit

    COMPILED = True
except ImportError:  # installed without the `fast` extra: the same loops, as plain Python
    COMPILED = False

    def njit(*_args: Any, **_kwargs: Any) -> Callable[[Any], Any]:  # type: ignore[no-redef]
        """Without numba, ``@njit(...)`` leaves the function as written."""
        return lambda function: function


# a term of the Thompson integral below this is dropped: the probabilities it could change
# move by less than 1e-17 (the quadrature's own error is far larger)
NEGLIGIBLE = 1e-17


@njit(cache=True)
def softmax_pick(
    ucb: FloatArray, eligible: np.ndarray, temperature: float, top: float, u: float
) -> tuple[FloatArray, int]:  # pragma: no cover - compiled
    """``p(a)`` proportional to ``exp((ucb_a - top) / T)`` over the ``eligible`` arms (a boolean
    mask; ``top`` the largest eligible bound), and the arm that the uniform ``u`` picks: the
    first whose cumulative weight exceeds ``u`` times the total."""
    k = ucb.shape[0]
    weights = np.zeros(k)
    total = 0.0
    for a in range(k):
        if eligible[a]:
            w = np.exp((ucb[a] - top) / temperature)
            weights[a] = w
            total += w
    target = u * total
    running = 0.0
    arm = -1
    last = -1
    for a in range(k):
        if weights[a] > 0.0:
            running += weights[a]
            last = a
            if running > target:
                arm = a
                break
    if arm < 0:  # rounding at the top of the cumulative sum: the last arm with weight
        arm = last
    return weights / total, arm


@njit(cache=True)
def _interp(x: float, grid: FloatArray, values: FloatArray, row: int) -> float:
    """``np.interp(x, grid, values[row])`` on the uniform ``grid`` (the same formula)."""
    n = grid.shape[0]
    if x <= grid[0]:
        return float(values[row, 0])
    if x >= grid[n - 1]:
        return float(values[row, n - 1])
    j = int((x - grid[0]) / (grid[1] - grid[0]))
    j = min(max(j, 0), n - 2)
    while j > 0 and grid[j] > x:
        j -= 1
    while j < n - 2 and grid[j + 1] <= x:
        j += 1
    slope = (values[row, j + 1] - values[row, j]) / (grid[j + 1] - grid[j])
    return float(slope * (x - grid[j]) + values[row, j])


@njit(cache=True)
def thompson_pick(
    z: FloatArray,
    c: FloatArray,
    s: FloatArray,
    eligible: np.ndarray,
    rows: np.ndarray,
    maps: FloatArray,
    grid: FloatArray,
    nodes: FloatArray,
    cdfs: FloatArray,
    u0: float,
    step: float,
    size: int,
    weights: FloatArray,
    max_exact: int,
) -> tuple[FloatArray, int, FloatArray, bool]:  # pragma: no cover - compiled
    """The played draw ``c + s T(z)`` of every arm (``T_a`` the identity for row 0, else
    ``maps[rows[a]]`` on ``grid``); the eligible arm with the largest (-1 if that is not
    finite); the probability that each eligible arm's draw is the largest (``wins``,
    normalised); and whether that probability is exact. It is not (and is left to the
    Monte-Carlo estimate) where draws tie with positive probability (an eligible arm without
    spread), a draw's form is not finite, or more than ``max_exact`` arms are eligible."""
    k = c.shape[0]
    m = eligible.shape[0]
    draws = np.empty(k)
    exact = m <= max_exact
    for a in range(k):
        if not (np.isfinite(c[a]) and np.isfinite(s[a])):
            exact = False
        t = z[a] if rows[a] == 0 else _interp(z[a], grid, maps, rows[a])
        draws[a] = c[a] + s[a] * t
    arm = -1
    best = -np.inf
    for i in range(m):
        a = eligible[i]
        if not s[a] > 0.0:
            exact = False
        if draws[a] > best:
            best = draws[a]
            arm = a
    if not np.isfinite(best):
        arm = -1
    probs = np.zeros(k)
    if m == 1:
        probs[eligible[0]] = 1.0
        return draws, arm, probs, True
    if not exact:
        return draws, arm, probs, False
    probs = wins(c, s, eligible, rows, nodes, cdfs, u0, step, size, weights)
    total = probs.sum()
    if not (np.isfinite(total) and total > 0.0):
        return draws, arm, probs, False
    return draws, arm, probs / total, True


@njit(cache=True)
def wins(
    c: FloatArray,
    s: FloatArray,
    eligible: np.ndarray,
    rows: np.ndarray,
    nodes: FloatArray,
    cdfs: FloatArray,
    u0: float,
    step: float,
    size: int,
    weights: FloatArray,
) -> FloatArray:  # pragma: no cover - compiled
    """``P(a) = sum_j w_j prod_{b != a} G_b((c_a + s_a T_a(z_j) - c_b) / s_b)`` over the
    eligible arms, with ``T_a(z_j) = nodes[rows[a], j]`` and ``G_b`` row ``rows[b]`` of the
    flattened ``cdfs``, interpolated on the uniform grid; 0 for the other arms.

    The competitors are taken strongest (largest ``c``) first, so a losing arm's product falls
    below ``NEGLIGIBLE`` (and stops) within a factor or two."""
    m = eligible.shape[0]
    order = eligible[np.argsort(-c[eligible], kind="mergesort")]
    scale = np.empty(m)
    shift = np.empty(m)
    base = np.empty(m, dtype=np.intp)
    for i in range(m):  # (y - c_b) / s_b on the grid's index scale: y * scale + shift
        b = order[i]
        scale[i] = 1.0 / (s[b] * step)
        shift[i] = -(c[b] / s[b] + u0) / step
        base[i] = rows[b] * size
    out = np.zeros(c.shape[0])
    top = size - 1
    for ia in range(m):
        a = order[ia]
        total = 0.0
        for j in range(weights.shape[0]):
            y = c[a] + s[a] * nodes[rows[a], j]
            product = 1.0
            for ib in range(m):
                if ib == ia:
                    continue
                pos = y * scale[ib] + shift[ib]
                if pos <= 0.0:
                    g = cdfs[base[ib]]
                elif pos >= top:
                    g = cdfs[base[ib] + top]
                else:
                    cell = int(pos)
                    frac = pos - cell
                    g = cdfs[base[ib] + cell] * (1.0 - frac) + cdfs[base[ib] + cell + 1] * frac
                product *= g
                if product < NEGLIGIBLE:
                    product = 0.0
                    break
            total += weights[j] * product
        out[a] = total
    return out
