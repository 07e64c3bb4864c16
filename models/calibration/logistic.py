"""One-feature logistic regression with an L2 penalty on the slope, by Newton's method.

It minimises ``C * sum(log(1 + exp(z)) - y z) + w^2 / 2`` over ``z = w u + c``: the objective of
scikit-learn's ``LogisticRegression(C=C)`` (intercept unpenalised; tested against it), without
importing scikit-learn at the service's start-up. Two parameters, so each Newton step is a 2x2
solve; a halving line search keeps every step downhill.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit, log_expit

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray


def _objective(u: FloatArray, y: FloatArray, c_reg: float, w: float, c: float) -> float:
    z = w * u + c
    # log(1 + exp(z)) - y z, written stably: log(1 + exp(z)) = z - log(sigmoid(z))
    loss = np.sum(-log_expit(z) + (1.0 - y) * z)
    return float(c_reg * loss + 0.5 * w * w)


def fit_logistic(
    u: FloatArray, y: FloatArray, *, regularization: float, tol: float = 1e-10, soft: bool = False
) -> tuple[float, float]:
    """``(w, c)`` of the penalised logistic fit of 0/1 ``y`` on ``u`` (with ``soft``, targets
    anywhere in [0, 1]: the cross-entropy to them, as a sigmoid recalibrator is fit).

    Forecasts of 20% and 80% that came true 20% and 80% of the time are calibrated: the fit is
    the identity on ``u = logit(p)``.

    >>> u = np.log(np.array([0.25] * 5 + [4.0] * 5))  # logit(0.2), logit(0.8)
    >>> y = np.array([1, 0, 0, 0, 0, 1, 1, 1, 1, 0], dtype=float)
    >>> w, c = fit_logistic(u, y, regularization=1e4)
    >>> round(w, 3), round(abs(c), 3)
    (1.0, 0.0)
    """
    if soft:
        if not np.all((y >= 0.0) & (y <= 1.0)) or np.ptp(y) == 0.0:
            raise ModelInputError("soft targets must lie in [0, 1] and not all be equal")
    elif not np.all((y == 0.0) | (y == 1.0)) or np.unique(y).size < 2:
        raise ModelInputError("a logistic fit needs 0/1 outcomes of both kinds")
    w, c = 1.0, 0.0  # the identity of Platt scaling on logit(p)
    value = _objective(u, y, regularization, w, c)
    for _ in range(100):
        p = expit(w * u + c)
        r = p - y
        grad = np.array([regularization * np.dot(r, u) + w, regularization * np.sum(r)])
        s = p * (1.0 - p)
        h_wc = regularization * np.dot(s, u)
        hess = np.array(
            [[regularization * np.dot(s, u * u) + 1.0, h_wc], [h_wc, regularization * np.sum(s)]]
        )
        try:
            step = np.linalg.solve(hess, grad)
        except np.linalg.LinAlgError:  # a flat direction: fall back to the gradient
            step = grad / max(float(np.abs(np.diag(hess)).max()), 1.0)
        t = 1.0
        while t > 1e-12:
            nw, nc = w - t * step[0], c - t * step[1]
            new_value = _objective(u, y, regularization, nw, nc)
            if new_value <= value:
                break
            t *= 0.5
        else:
            break  # no downhill step left: at the optimum to rounding
        w, c, old = nw, nc, value
        value = new_value
        if abs(old - value) <= tol * max(1.0, abs(value)) and np.abs(t * step).max() < 1e-9:
            break
    return float(w), float(c)
