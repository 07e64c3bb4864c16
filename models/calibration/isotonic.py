"""Isotonic regression by pool-adjacent-violators (Barlow et al., 1972), in numpy.

It gives the knots that scikit-learn's ``IsotonicRegression(increasing=True, y_min, y_max,
out_of_bounds="clip")`` stores as ``X_thresholds_`` and ``y_thresholds_`` (tested against it),
without importing scikit-learn: the bandit service imports this at start-up, and scikit-learn
alone took 2.3 s of it (bench/startup.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from caldec.models.errors import check_fitted
from caldec.models.types import FloatArray


def pool_adjacent_violators(y: FloatArray, weight: FloatArray) -> FloatArray:
    """The non-decreasing sequence closest to ``y`` in weighted least squares.

    >>> pool_adjacent_violators(np.array([1.0, 3.0, 2.0, 4.0]), np.ones(4)).tolist()
    [1.0, 2.5, 2.5, 4.0]
    """
    means: list[float] = []
    weights: list[float] = []
    counts: list[int] = []
    for value, w in zip(y.tolist(), weight.tolist(), strict=True):
        mean, total, count = value, w, 1
        while means and means[-1] >= mean:  # pool with the block before while it violates
            prev_w = weights.pop()
            total_w = prev_w + total
            mean = (means.pop() * prev_w + mean * total) / total_w
            total = total_w
            count += counts.pop()
        means.append(mean)
        weights.append(total)
        counts.append(count)
    return np.repeat(np.asarray(means, dtype=np.float64), counts)


def isotonic_knots(
    x: FloatArray, y: FloatArray, *, y_min: float, y_max: float
) -> tuple[FloatArray, FloatArray]:
    """The knots of the isotonic fit of ``y`` on ``x``, clipped to ``[y_min, y_max]``; the fit
    is ``np.interp`` through them (constant beyond the ends).

    Ties in ``x`` are averaged first, and a knot whose neighbours have the same value is
    dropped (it changes no interpolated value), as scikit-learn does.

    >>> kx, ky = isotonic_knots(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 1.0, 0.0, 1.0]),
    ...                         y_min=0.0, y_max=1.0)
    >>> kx.tolist(), ky.tolist()
    ([0.0, 1.0, 2.0, 3.0], [0.0, 0.5, 0.5, 1.0])
    """
    order = np.lexsort((y, x))
    xs, ys = x[order], y[order]
    unique_x, start, counts = np.unique(xs, return_index=True, return_counts=True)
    sums = np.add.reduceat(ys, start)
    weight = counts.astype(np.float64)
    fitted = np.clip(pool_adjacent_violators(sums / weight, weight), y_min, y_max)
    keep = np.ones(unique_x.size, dtype=bool)
    if unique_x.size > 2:
        keep[1:-1] = (fitted[1:-1] != fitted[:-2]) | (fitted[1:-1] != fitted[2:])
    return unique_x[keep].astype(np.float64), fitted[keep].astype(np.float64)


class Knots:
    """What an isotonic fit stores: its knots (``knots_x_``, ``knots_y_``) and how many
    points it saw (``n_points_``)."""

    knots_x_: FloatArray
    knots_y_: FloatArray
    n_points_: int

    def knots_state(self) -> dict[str, Any]:
        check_fitted(self, "knots_x_")
        x, y = self.knots_x_.copy(), self.knots_y_.copy()
        return {"knots_x": x, "knots_y": y, "n_points": self.n_points_}

    def read_knots(self, state: dict[str, Any]) -> None:
        self.knots_x_ = np.asarray(state["knots_x"], dtype=np.float64)
        self.knots_y_ = np.asarray(state["knots_y"], dtype=np.float64)
        self.n_points_ = int(state["n_points"])
