"""Calibration maps for binary outcomes: ``g: [0, 1] -> [0, 1]`` with ``P(y = 1 | p) = g(p)``.

A Gaussian quantile recalibration of 0/1 rewards is ill-posed (the PIT of a discrete outcome is
not uniform even for a perfect forecaster); the paper's section 2.3 uses Platt scaling for
discrete outcomes, and isotonic regression is the non-parametric alternative
(docs/paper-notes.md, section 1).
Both are fit on ``(p_t, y_t)`` pairs of a forecast probability and the observed outcome.
"""

from __future__ import annotations

from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import expit, logit

from caldec.models.calibration.isotonic import Knots, isotonic_knots
from caldec.models.calibration.logistic import fit_logistic
from caldec.models.errors import ModelInputError, check_fitted
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array, check_probabilities

BinaryCalibratorKind = Literal["platt", "isotonic"]
LOGIT_CLIP = 1e-4


def _pairs(prob: ArrayLike, y_true: ArrayLike) -> tuple[FloatArray, FloatArray]:
    p = check_probabilities(as_finite_array(prob, "prob", ndim=1), "prob")
    y = as_finite_array(y_true, "y_true", ndim=1)
    if p.shape != y.shape:
        raise ModelInputError("prob and y_true must have the same shape")
    if not np.all((y == 0.0) | (y == 1.0)):
        raise ModelInputError("y_true must be 0 or 1")
    if p.size < 2:
        raise ModelInputError("a probability calibrator needs at least 2 points")
    return p, y


def bernoulli_noise(prob: FloatArray) -> float:
    """``sqrt(mean p (1 - p))``: the noise standard deviation of 0/1 outcomes that calibrated
    probabilities ``p`` imply, on average over the points."""
    return float(np.sqrt(np.mean(prob * (1.0 - prob))))


class ProbabilityCalibrator(Protocol):
    """What CalLinUCB and the refit need of a binary-outcome calibrator. ``noise_`` is
    ``bernoulli_noise`` of its calibrated fit points: the reward noise scale it implies."""

    n_points_: int
    noise_: float

    def fit(self, prob: ArrayLike, y_true: ArrayLike) -> ProbabilityCalibrator: ...

    def transform(self, prob: ArrayLike) -> FloatArray: ...

    def to_state(self) -> dict[str, Any]: ...


class PlattCalibrator:
    """Platt scaling ``g(p) = sigmoid(w * logit(p) + c)`` (Platt, 1999; paper section 2.3).

    Fit by logistic regression on ``logit(p)`` (``models.calibration.logistic``, the objective
    of scikit-learn's ``LogisticRegression``) with a weak L2 penalty
    (``C = 1e4``), which keeps the fit finite when the outcomes are separable; ``p`` is clipped
    to ``[1e-4, 1 - 1e-4]`` before ``logit``. The family contains the identity (``w = 1``,
    ``c = 0``).

    >>> g = PlattCalibrator().fit([0.2, 0.4, 0.6, 0.8] * 50, [0, 0, 1, 1] * 50)
    >>> bool(g.transform([0.8])[0] > 0.8)  # the forecasts were under-confident
    True
    """

    def __init__(self, *, regularization: float = 1e4) -> None:
        self.regularization = regularization
        self.n_points_ = 0

    def fit(self, prob: ArrayLike, y_true: ArrayLike) -> PlattCalibrator:
        """Fit ``w`` and ``c`` by logistic regression on ``logit(p)``; returns ``self``."""
        p, y = _pairs(prob, y_true)
        if np.unique(y).size < 2:
            raise ModelInputError("Platt scaling needs both outcomes in y_true")
        u = logit(np.clip(p, LOGIT_CLIP, 1.0 - LOGIT_CLIP))
        self.w_, self.c_ = fit_logistic(u, y, regularization=self.regularization)
        self.n_points_ = int(p.size)
        self.noise_ = bernoulli_noise(self.transform(p))
        return self

    def transform(self, prob: ArrayLike) -> FloatArray:
        """``g(p)``."""
        check_fitted(self, "w_")
        p = np.clip(np.asarray(prob, dtype=np.float64), LOGIT_CLIP, 1.0 - LOGIT_CLIP)
        return np.asarray(expit(self.w_ * logit(p) + self.c_), dtype=np.float64)

    def to_state(self) -> dict[str, Any]:
        check_fitted(self, "w_")
        return {
            "kind": "platt",
            "w": self.w_,
            "c": self.c_,
            "n_points": self.n_points_,
            "noise": self.noise_,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> PlattCalibrator:
        g = cls()
        g.w_, g.c_ = float(state["w"]), float(state["c"])
        g.n_points_ = int(state["n_points"])
        g.noise_ = float(state["noise"])
        return g


class IsotonicProbabilityCalibrator(Knots):
    """Isotonic regression of ``y`` on ``p`` (Zadrozny and Elkan, 2002), piecewise linear
    through its knots and constant beyond them.

    >>> g = IsotonicProbabilityCalibrator().fit([0.1, 0.2, 0.8, 0.9] * 10, [0, 0, 1, 1] * 10)
    >>> g.transform([0.05, 0.95]).tolist()
    [0.0, 1.0]
    """

    def __init__(self) -> None:
        self.n_points_ = 0

    def fit(self, prob: ArrayLike, y_true: ArrayLike) -> IsotonicProbabilityCalibrator:
        p, y = _pairs(prob, y_true)
        self.knots_x_, self.knots_y_ = isotonic_knots(p, y, y_min=0.0, y_max=1.0)
        self.n_points_ = int(p.size)
        self.noise_ = bernoulli_noise(self.transform(p))
        return self

    def transform(self, prob: ArrayLike) -> FloatArray:
        check_fitted(self, "knots_x_")
        return np.interp(np.asarray(prob, dtype=np.float64), self.knots_x_, self.knots_y_)

    def to_state(self) -> dict[str, Any]:
        return {"kind": "isotonic-binary", **self.knots_state(), "noise": self.noise_}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> IsotonicProbabilityCalibrator:
        g = cls()
        g.read_knots(state)
        g.noise_ = float(state["noise"])
        return g


def make_probability_calibrator(kind: BinaryCalibratorKind) -> ProbabilityCalibrator:
    """A new, unfitted binary-outcome calibrator of ``kind``."""
    stored_kind = {"platt": "platt", "isotonic": "isotonic-binary"}.get(kind)
    if stored_kind is None:
        raise ModelInputError(f"unknown binary calibrator kind {kind!r}")
    return _kind(stored_kind)()


def probability_calibrator_from_state(state: dict[str, Any]) -> ProbabilityCalibrator:
    return _kind(str(state["kind"])).from_state(state)


def _kind(stored_kind: str) -> type[PlattCalibrator | IsotonicProbabilityCalibrator]:
    by_kind = {"platt": PlattCalibrator, "isotonic-binary": IsotonicProbabilityCalibrator}
    if stored_kind not in by_kind:
        raise ModelInputError(f"unknown binary calibrator kind {stored_kind!r}")
    return by_kind[stored_kind]
