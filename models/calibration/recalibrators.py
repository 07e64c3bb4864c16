"""Recalibrators: monotone maps ``R: [0, 1] -> [0, 1]`` that make ``R o F_t`` calibrated.

``IsotonicRecalibrator`` is the method of Kuleshov, Fenner and Ermon (2018; the paper's
Algorithm 2). For the MuJoCo tasks the paper adds "a final sigmoid recalibration layer" per
output dimension, trained with a cross-entropy loss (section 6.2.2):
``LogitSigmoidRecalibrator`` puts it on ``logit(p)``, a family that contains the identity;
``SigmoidRecalibrator`` is what the authors' released code does, the sigmoid on the raw ``p``,
which cannot represent it. Platt scaling for discrete (binary) outcomes (paper section 2.3)
is ``models.calibration.probability``. See docs/paper-notes.md, section 1.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal, Protocol, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import expit, logit, ndtri

from caldec.models.calibration.isotonic import Knots, isotonic_knots
from caldec.models.calibration.logistic import fit_logistic
from caldec.models.calibration.metrics import empirical_cdf
from caldec.models.errors import ModelInputError, check_fitted
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array, check_probabilities

RecalibratorKind = Literal["isotonic", "sigmoid", "sigmoid-logit"]
RECALIBRATOR_KINDS: tuple[str, ...] = ("isotonic", "sigmoid", "sigmoid-logit")
LOGIT_CLIP = 1e-6  # p and q are clipped to [1e-6, 1 - 1e-6] before logit


def _probabilities(p: ArrayLike, name: str) -> FloatArray:
    return check_probabilities(as_finite_array(p, name, ndim=1), name)


def _fit_points(pit: ArrayLike, what: str) -> tuple[FloatArray, FloatArray]:
    """The held-out PIT values and their empirical CDF, what every recalibrator fits to (at
    least 2 of them)."""
    p = _probabilities(pit, "pit")
    if p.size < 2:
        raise ModelInputError(f"{what} recalibration needs at least 2 PIT values")
    return p, empirical_cdf(p)


class Recalibrator(Protocol):
    """What CalLinUCB and the refit job need of a recalibrator."""

    n_points_: int

    def fit(self, pit: ArrayLike) -> Recalibrator: ...

    def transform(self, p: ArrayLike) -> FloatArray: ...

    def inverse(self, q: ArrayLike) -> FloatArray: ...

    def to_state(self) -> dict[str, Any]: ...


class IsotonicRecalibrator(Knots):
    """Isotonic regression of ``P_hat(p_t)`` on ``p_t`` (Kuleshov et al., 2018, Algorithm 1).

    The fitted map is piecewise linear through the isotonic knots, anchored at ``R(0) = 0`` and
    ``R(1) = 1`` [ours: so that ``R`` maps [0, 1] onto [0, 1] and has an inverse everywhere].
    ``inverse`` is the generalised inverse ``R^-1(q) = inf {p : R(p) >= q}``.

    >>> r = IsotonicRecalibrator().fit(np.linspace(0.0, 0.5, 101))  # too narrow forecasts
    >>> round(float(r.transform([0.25])[0]), 2), round(float(r.inverse([0.5])[0]), 2)
    (0.5, 0.25)
    """

    def __init__(self) -> None:
        self.n_points_ = 0

    def fit(self, pit: ArrayLike) -> IsotonicRecalibrator:
        """Fit on held-out PIT values; returns ``self``."""
        p, target = _fit_points(pit, "isotonic")
        x, y = isotonic_knots(p, target, y_min=0.0, y_max=1.0)
        if x[0] > 0.0:
            x, y = np.concatenate([[0.0], x]), np.concatenate([[0.0], y])
        if x[-1] < 1.0:
            x, y = np.concatenate([x, [1.0]]), np.concatenate([y, [1.0]])
        self.knots_x_ = x
        self.knots_y_ = np.maximum.accumulate(np.clip(y, 0.0, 1.0))
        self.n_points_ = int(p.size)
        return self

    def _check_fitted(self) -> None:
        check_fitted(self, "knots_x_")

    def transform(self, p: ArrayLike) -> FloatArray:
        """``R(p)``."""
        self._check_fitted()
        return np.interp(_probabilities(p, "p"), self.knots_x_, self.knots_y_)

    def inverse(self, q: ArrayLike) -> FloatArray:
        """``R^-1(q) = inf {p : R(p) >= q}``."""
        self._check_fitted()
        levels = _probabilities(q, "q")
        x, y = self.knots_x_, self.knots_y_
        right = np.clip(np.searchsorted(y, levels, side="left"), 1, y.size - 1)
        left = right - 1
        rise = y[right] - y[left]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(rise > 0, (levels - y[left]) / rise, 0.0)
        out = x[left] + np.clip(frac, 0.0, 1.0) * (x[right] - x[left])
        return np.where(levels <= y[0], x[0], out)

    def to_state(self) -> dict[str, Any]:
        return {"kind": "isotonic", **self.knots_state()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> IsotonicRecalibrator:
        r = cls()
        r.read_knots(state)
        return r


class _SigmoidOfTwo:
    """What the two sigmoid recalibrators share: the fitted ``A`` and ``B`` (``a_``, ``b_``)
    and their stored form."""

    kind: ClassVar[str]
    a_: float
    b_: float
    n_points_: int

    def _check_fitted(self) -> None:
        check_fitted(self, "a_")

    def to_state(self) -> dict[str, Any]:
        self._check_fitted()
        return {"kind": self.kind, "a": self.a_, "b": self.b_, "n_points": self.n_points_}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Self:
        r = cls()
        r.a_, r.b_ = float(state["a"]), float(state["b"])
        r.n_points_ = int(state["n_points"])
        return r


class SigmoidRecalibrator(_SigmoidOfTwo):
    """``R(p) = sigmoid(A * p + B)``, fit by cross-entropy to ``P_hat(p_t)`` (the authors' code).

    Adam with learning rate 5e-2, 200 epochs, batch 32, applied to the raw ``p`` (not
    ``logit(p)``), as in the released code. It cannot represent the identity: even a calibrated
    forecaster gets ``R(0) ~ 0.07`` and ``R(1) ~ 0.93`` (docs/paper-notes.md, section 1).
    """

    kind = "sigmoid"

    def __init__(
        self,
        *,
        learning_rate: float = 5e-2,
        epochs: int = 200,
        batch_size: int = 32,
        seed: int = 0,
    ) -> None:
        self.learning_rate = learning_rate
        self.epochs = epochs
        self.batch_size = batch_size
        self.seed = seed
        self.n_points_ = 0

    def fit(self, pit: ArrayLike) -> SigmoidRecalibrator:
        """Fit ``A`` and ``B`` with Adam on the binary cross-entropy; returns ``self``."""
        p, target = _fit_points(pit, "sigmoid")
        rng = np.random.default_rng(self.seed)
        params = np.array([1.0, 0.0])  # A, B [ours: the code's initial values are not given]
        m = np.zeros(2)
        v = np.zeros(2)
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        step = 0
        for _ in range(self.epochs):
            order = rng.permutation(p.size)
            for start in range(0, p.size, self.batch_size):
                idx = order[start : start + self.batch_size]
                x, t = p[idx], target[idx]
                err = expit(params[0] * x + params[1]) - t  # d BCE / d logit
                grad = np.array([np.mean(err * x), np.mean(err)])
                step += 1
                m = beta1 * m + (1 - beta1) * grad
                v = beta2 * v + (1 - beta2) * grad**2
                m_hat = m / (1 - beta1**step)
                v_hat = v / (1 - beta2**step)
                params = params - self.learning_rate * m_hat / (np.sqrt(v_hat) + eps)
        self.a_, self.b_ = float(params[0]), float(params[1])
        self.n_points_ = int(p.size)
        return self

    def transform(self, p: ArrayLike) -> FloatArray:
        """``R(p) = sigmoid(A p + B)``."""
        self._check_fitted()
        return np.asarray(expit(self.a_ * _probabilities(p, "p") + self.b_), dtype=np.float64)

    def inverse(self, q: ArrayLike) -> FloatArray:
        """``R^-1(q) = (logit(q) - B) / A``, clipped to [0, 1]."""
        self._check_fitted()
        levels = np.clip(_probabilities(q, "q"), 1e-12, 1 - 1e-12)
        slope = self.a_ if abs(self.a_) > 1e-12 else 1e-12
        return np.asarray(np.clip((logit(levels) - self.b_) / slope, 0.0, 1.0), dtype=np.float64)


class LogitSigmoidRecalibrator(_SigmoidOfTwo):
    """``R(p) = sigmoid(A * logit(p) + B)``, fit by cross-entropy to ``P_hat(p_t)``: the paper's
    sigmoid recalibration layer (section 6.2.2) on ``logit(p)``, where ``A = 1, B = 0`` is the
    identity, so a calibrated forecaster stays as it was (docs/paper-notes.md, section 1).

    [ours] The cross-entropy is minimised exactly, by Newton's method
    (``models.calibration.logistic``, with the weak slope penalty of Platt scaling), not by
    the code's 200 epochs of Adam: two parameters, and the optimum is unique.

    >>> r = LogitSigmoidRecalibrator().fit(np.linspace(0.001, 0.999, 999))  # calibrated
    >>> round(r.a_, 2), round(r.b_, 2)
    (1.0, 0.0)
    >>> narrow = LogitSigmoidRecalibrator().fit(np.linspace(0.25, 0.75, 999))  # too wide
    >>> round(float(narrow.transform([0.7])[0]), 2)  # the empirical CDF there is 0.9
    0.89
    """

    kind = "sigmoid-logit"

    def __init__(self, *, regularization: float = 1e4) -> None:
        self.regularization = regularization
        self.n_points_ = 0

    def fit(self, pit: ArrayLike) -> LogitSigmoidRecalibrator:
        """Fit ``A`` and ``B`` on held-out PIT values; returns ``self``."""
        p, target = _fit_points(pit, "sigmoid")
        u = logit(np.clip(p, LOGIT_CLIP, 1.0 - LOGIT_CLIP))
        self.a_, self.b_ = fit_logistic(u, target, regularization=self.regularization, soft=True)
        self.n_points_ = int(p.size)
        return self

    def transform(self, p: ArrayLike) -> FloatArray:
        """``R(p) = sigmoid(A logit(p) + B)``."""
        self._check_fitted()
        u = logit(np.clip(_probabilities(p, "p"), LOGIT_CLIP, 1.0 - LOGIT_CLIP))
        return np.asarray(expit(self.a_ * u + self.b_), dtype=np.float64)

    def inverse(self, q: ArrayLike) -> FloatArray:
        """``R^-1(q) = sigmoid((logit(q) - B) / A)``."""
        self._check_fitted()
        levels = np.clip(_probabilities(q, "q"), LOGIT_CLIP, 1.0 - LOGIT_CLIP)
        slope = self.a_ if self.a_ > 1e-12 else 1e-12  # a non-increasing fit: the flattest map
        return np.asarray(expit((logit(levels) - self.b_) / slope), dtype=np.float64)


_BY_KIND: dict[str, type[IsotonicRecalibrator | SigmoidRecalibrator | LogitSigmoidRecalibrator]] = {
    "isotonic": IsotonicRecalibrator,
    "sigmoid": SigmoidRecalibrator,
    "sigmoid-logit": LogitSigmoidRecalibrator,
}


def _kind(kind: str) -> type[IsotonicRecalibrator | SigmoidRecalibrator | LogitSigmoidRecalibrator]:
    if kind not in _BY_KIND:
        raise ModelInputError(f"unknown recalibrator kind {kind!r}")
    return _BY_KIND[kind]


def make_recalibrator(kind: RecalibratorKind, seed: int = 0) -> Recalibrator:
    """A new, unfitted recalibrator of ``kind``."""
    return SigmoidRecalibrator(seed=seed) if kind == "sigmoid" else _kind(kind)()


def recalibrator_from_state(state: dict[str, Any]) -> Recalibrator:
    """Rebuild a fitted recalibrator from its ``to_state`` dict."""
    return _kind(str(state["kind"])).from_state(state)


def recalibrated_gaussian_quantile(
    y_pred: ArrayLike,
    y_std: ArrayLike,
    recalibrator: Recalibrator,
    level: float,
    clip: float = 1e-10,
) -> FloatArray:
    """Quantile ``F^-1(R^-1(q))`` of recalibrated Gaussian forecasts (docs/paper-notes.md,
    section 1).

    >>> r = IsotonicRecalibrator().fit(np.linspace(0.0, 1.0, 101))  # already calibrated
    >>> abs(float(recalibrated_gaussian_quantile([0.0], [1.0], r, 0.5)[0])) < 0.02
    True
    """
    mu = as_finite_array(y_pred, "y_pred", ndim=1)
    sd = as_finite_array(y_std, "y_std", ndim=1)
    if mu.shape != sd.shape:
        raise ModelInputError("y_pred and y_std must have the same shape")
    if not 0.0 <= level <= 1.0:
        raise ModelInputError("level must lie in [0, 1]")
    inv = float(np.clip(recalibrator.inverse([level])[0], clip, 1.0 - clip))
    return np.asarray(mu + sd * ndtri(inv), dtype=np.float64)


def sample_recalibrated_gaussian(
    y_pred: ArrayLike,
    y_std: ArrayLike,
    recalibrator: Recalibrator,
    n_samples: int,
    rng: np.random.Generator,
    clip: float = 1e-10,
) -> FloatArray:
    """Samples ``F^-1(R^-1(u))``, ``u ~ U(0, 1)``: shape ``(n_samples, len(y_pred))``."""
    mu = as_finite_array(y_pred, "y_pred", ndim=1)
    sd = as_finite_array(y_std, "y_std", ndim=1)
    if mu.shape != sd.shape:
        raise ModelInputError("y_pred and y_std must have the same shape")
    u = rng.uniform(size=(n_samples, mu.size))
    inv = np.clip(recalibrator.inverse(u.ravel()).reshape(u.shape), clip, 1.0 - clip)
    return np.asarray(mu + sd * ndtri(inv), dtype=np.float64)
