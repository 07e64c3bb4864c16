"""CalLinUCB: LinUCB scored from a *recalibrated reward forecast* (NOTES section 3).

LinUCB's ``N(mu_a, s_a^2)`` is the posterior of arm ``a``'s *mean* reward; its width shrinks like
``1/sqrt(n)`` while the reward noise does not, so it cannot be calibrated against observed
rewards. What can is the predictive forecast of one reward:

* continuous rewards: ``F_a(r | x) = N(mu_a, f_a^2)``, ``f_a = sigma_a sqrt(1 + x^T A_a^-1 x)``
  with ``sigma_a^2 = (nu_0 + RSS_a) / (nu_0 + max(n_a - d, 0))``, a residual-noise estimate
  shrunk to the prior ``sigma^2 = 1`` with ``nu_0`` pseudo-observations [ours];
* 0/1 rewards: a Bernoulli forecast with ``p_a = clip(mu_a, 0, 1)``.

A recalibrator is fit on forecasts of rewards the model had not learned yet (prequential: under
the model that made the decision; holdout: under the model refit without a fresh random part of
the log, Algorithm 1): isotonic regression of the PIT values' empirical CDF (Kuleshov et al.,
2018) for continuous rewards, Platt scaling or isotonic regression of ``y`` on ``p`` for binary
ones (paper section 2.3).

The score [ours: the paper gives no formula]. With ``s_a`` the posterior standard deviation of
the mean (``sigma_a sqrt(x^T A^-1 x)``, or ``sqrt(x^T A^-1 x)`` without ``estimate_noise``):

* ``expected_a``: the recalibrated expected reward. Continuous: ``E[R o F_a] = mu_a + f_a m_R``
  with ``m_R = E[Phi^-1(R^-1(U))]``, ``U ~ U(0, 1)``. Binary: ``g(p_a)`` (continued with slope 1
  outside [0, 1] so that the identity map gives back ``mu_a``).
* ``score="quantile"`` (shipped): ``expected_a + alpha c_a s_a``. Continuous:
  ``c_a = (z_q - z_0.5) / a`` with ``z_l = Phi^-1(R^-1(l))``, ``q = Phi(a)`` and
  ``a = max(alpha, 1)``: how far the recalibrated ``q``-quantile of a reward lies above its
  median, in the forecast's units [ours: ``a >= 1`` because close to the median an isotonic
  map's steps, not the spread, decide the difference; docs/table1 measured the collapse].
  Observed rewards that spread ``c`` times as wide as the forecast says mean that the noise, and
  with it the uncertainty of the mean, is ``c`` times what the model thinks. Binary:
  ``g(mu_a + alpha s_a)``, the recalibrated probability at the mean's upper bound.
* ``score="scaled"``: the same with the width from the recalibrated forecast's moments,
  ``c_a = sd(Phi^-1(R^-1(U)))`` (its tails are cut by ``quantile_clip``, so very overconfident
  forecasts get too little width). Binary: ``c_a`` is the slope of ``g`` over
  ``mu_a +- alpha s_a`` (the delta method).
* ``score="mean"``: ``expected_a + alpha s_a`` (the recalibrated mean, LinUCB's width).

For 0/1 rewards (every form) ``s_a`` is ``sqrt(x^T A^-1 x)`` times the noise
``sqrt(mean g (1 - g))`` that the calibrated probabilities imply on the calibration points, not
the regression's residual ``sigma_a`` [ours: measured better in docs/table1].

With continuous rewards every form is LinUCB(alpha) with the same ``estimate_noise`` when the
recalibrator is the identity (a calibrated forecast: ``m_R = 0``, ``c = 1``), up to rounding;
so is every policy until a recalibrator has seen ``min_calibration_points`` points. (Platt's
identity ``w = 1, c = 0`` returns ``p`` only within its ``1e-4`` logit clip.) The effective
``z_a = (ucb_a - expected_a) / s_a`` is the optimism in posterior standard deviations of the
mean. docs/table1 compares the forms and the reward types on every data set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import norm

from models.bandits.linucb import ArmScores, LinUCB, LinUCBConfig
from models.calibration.metrics import gaussian_pit
from models.calibration.probability import (
    BinaryCalibratorKind,
    ProbabilityCalibrator,
    make_probability_calibrator,
    probability_calibrator_from_state,
)
from models.calibration.recalibrators import (
    Recalibrator,
    RecalibratorKind,
    make_recalibrator,
    recalibrator_from_state,
)
from models.errors import ModelInputError
from models.types import FloatArray
from models.validation import as_finite_array

GLOBAL = "global"
FORECAST = "predictive"  # stored with every recalibrator state; older states are not loaded
RewardType = Literal["auto", "continuous", "binary"]
ScoreForm = Literal["scaled", "quantile", "mean"]
_GRID = (np.arange(4000) + 0.5) / 4000  # quadrature points of U(0, 1) for m_R and s_R
_GRID_SD = float(np.std(norm.ppf(_GRID)))  # what the identity map gives (0.9998, not 1)
_MAX_QUANTILE_Z = 8.0


@dataclass(frozen=True)
class CalLinUCBConfig(LinUCBConfig):
    """LinUCB parameters plus the forecast and recalibration ones.

    Parameters
    ----------
    recalibrator
        Continuous rewards: ``"isotonic"`` (Kuleshov et al., 2018) or ``"sigmoid"`` (the MuJoCo
        code's sigmoid on the raw PIT).
    binary_recalibrator
        0/1 rewards: ``"platt"`` (paper section 2.3) or ``"isotonic"``.
    reward_type
        ``"continuous"``, ``"binary"``, or ``"auto"``: binary once ``auto_binary_after`` rewards
        have arrived and every one was 0 or 1, continuous from the first other value on (for
        good). Until it is decided no recalibrator is fit and the policy is LinUCB.
    score
        How the score is made from the recalibrated forecast (module docstring).
    per_arm
        One recalibrator per arm instead of one shared by all arms.
    min_calibration_points
        Below this many points a recalibrator is not used and the arm is scored as LinUCB.
    quantile_clip
        ``R^-1(u)`` is clipped to ``[clip, 1 - clip]`` before ``Phi^-1`` [ours].
    seed
        Seed of the sigmoid recalibrator's minibatch order.
    """

    recalibrator: RecalibratorKind = "isotonic"
    binary_recalibrator: BinaryCalibratorKind = "platt"
    reward_type: RewardType = "continuous"
    score: ScoreForm = "quantile"
    per_arm: bool = False
    min_calibration_points: int = 30
    quantile_clip: float = 1e-4
    auto_binary_after: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.recalibrator not in ("isotonic", "sigmoid"):
            raise ModelInputError("recalibrator must be 'isotonic' or 'sigmoid'")
        if self.binary_recalibrator not in ("platt", "isotonic"):
            raise ModelInputError("binary_recalibrator must be 'platt' or 'isotonic'")
        if self.reward_type not in ("auto", "continuous", "binary"):
            raise ModelInputError("reward_type must be 'auto', 'continuous' or 'binary'")
        if self.score not in ("scaled", "quantile", "mean"):
            raise ModelInputError("score must be 'scaled', 'quantile' or 'mean'")
        if self.min_calibration_points < 2:
            raise ModelInputError("min_calibration_points must be at least 2")
        if not 0 < self.quantile_clip < 0.5:
            raise ModelInputError("quantile_clip must be in (0, 0.5)")
        if self.auto_binary_after < 1:
            raise ModelInputError("auto_binary_after must be at least 1")


@dataclass(frozen=True)
class _Width:
    """What a continuous recalibrator does to the forecast: mean shift ``m`` and width ``c``
    (both per arm, in units of the forecast's standard deviation)."""

    shift: FloatArray
    width: FloatArray
    alpha_width: FloatArray  # alpha * width, for the hot path


class CalLinUCB(LinUCB):
    """LinUCB scored from a recalibrated predictive forecast.

    >>> policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=1, reward_type="continuous"))
    >>> overconfident = np.r_[np.linspace(0.0, 0.05, 25), np.linspace(0.95, 1.0, 25)]
    >>> _ = policy.fit_recalibration([0] * 50, overconfident)
    >>> bool(policy.effective_z([1.0])[0] > 1.0)  # rewards spread wider: a wider bound
    True
    """

    config: CalLinUCBConfig

    def __init__(self, config: CalLinUCBConfig) -> None:
        super().__init__(config)
        self.recalibrators_: dict[str, Recalibrator] = {}
        self.calibrators_: dict[str, ProbabilityCalibrator] = {}
        self.n_nonbinary_ = 0
        self.noise_var_: FloatArray = np.ones(config.n_arms)
        self._sigma: FloatArray = np.ones(config.n_arms)  # sqrt(noise_var_), for the hot path
        self._width: _Width | None = None
        self._binary_groups_cache: list[tuple[ProbabilityCalibrator, Any]] | None = None

    # --------------------------------------------------------------- forecast
    def reward_type(self) -> Literal["continuous", "binary"] | None:
        """The reward type the forecast uses; ``None`` while ``auto`` has not decided."""
        if self.config.reward_type != "auto":
            return self.config.reward_type
        if self.n_nonbinary_ != 0:  # -1: a state from before reward types (continuous)
            return "continuous"
        if int(self.n_.sum()) >= self.config.auto_binary_after:
            return "binary"
        return None

    def _noise_var(self, arm: int) -> float:
        """``sigma_a^2`` of one arm (``LinUCB.arm_noise_var``), or 1 without ``estimate_noise``."""
        return self.arm_noise_var(arm) if self.config.estimate_noise else 1.0

    def noise_std(self) -> FloatArray:
        """``sigma_a`` per arm (cached; ones without ``estimate_noise``)."""
        return self._sigma.copy()

    def forecast_rows(self, arms: ArrayLike, contexts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The predictive forecast ``(mu, f)`` of row ``i``'s arm ``arms[i]`` at ``contexts[i]``:
        ``f = sigma sqrt(1 + x^T A^-1 x) = hypot(sigma, s)``, as ``score`` computes it."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        mean, std = self.predict_rows(arm_idx, contexts)
        return mean, np.hypot(self._sigma[arm_idx], std)

    def pit(self, arms: ArrayLike, contexts: ArrayLike, rewards: ArrayLike) -> FloatArray:
        """PIT values ``F_a(r)`` of observed rewards under the predictive Gaussian forecast."""
        r = as_finite_array(rewards, "rewards", ndim=1)
        mean, fstd = self.forecast_rows(arms, contexts)
        if r.shape != mean.shape:
            raise ModelInputError("arms, contexts and rewards must have the same length")
        return gaussian_pit(mean, fstd, r)

    # ---------------------------------------------------------------- learning
    def update(self, arm: int, context: ArrayLike, reward: float) -> Self:
        super().update(arm, context, reward)
        r = float(reward)
        if r != 0.0 and r != 1.0 and self.n_nonbinary_ >= 0:
            self.n_nonbinary_ += 1
        if self.config.estimate_noise:
            self._set_noise(int(arm))
        return self

    def _set_noise(self, arm: int) -> None:
        var = self._noise_var(arm)
        self.noise_var_[arm] = var
        self._sigma[arm] = math.sqrt(var)

    def refactor(self, arm: int) -> None:
        super().refactor(arm)
        self._set_noise(arm)

    def checkpoint(self, arms: ArrayLike) -> dict[str, Any]:
        saved = super().checkpoint(arms)
        idx = saved["arms"]
        saved.update(
            noise_var=self.noise_var_[idx].copy(),
            sigma=self._sigma[idx].copy(),
            n_nonbinary=self.n_nonbinary_,
        )
        return saved

    def restore(self, saved: dict[str, Any]) -> None:
        super().restore(saved)
        idx = saved["arms"]
        self.noise_var_[idx] = saved["noise_var"]
        self._sigma[idx] = saved["sigma"]
        self.n_nonbinary_ = int(saved["n_nonbinary"])

    def without(self, arms: ArrayLike, contexts: ArrayLike, rewards: ArrayLike) -> CalLinUCB:
        """A copy of the regression with these (already learned) rows taken out again, and no
        recalibrator: the model Algorithm 1 trains on ``D_train`` when ``D_cal`` is these rows.

        ``A_a -= sum x x^T``, ``b_a -= sum r x``, then ``A_a^-1`` by Cholesky; costs
        ``O(m d^2 + K d^3)`` for ``m`` rows.
        """
        arm_idx = np.asarray(arms, dtype=np.int64)
        x = as_finite_array(contexts, "contexts", ndim=2)
        r = as_finite_array(rewards, "rewards", ndim=1)
        if not arm_idx.shape[0] == x.shape[0] == r.shape[0]:
            raise ModelInputError("arms, contexts and rewards must have the same length")
        out = CalLinUCB(self.config)
        out.load_state(self.regression_state())
        out.n_nonbinary_ = self.n_nonbinary_
        for arm in np.unique(arm_idx):
            rows = arm_idx == arm
            if int(rows.sum()) > int(self.n_[arm]):
                raise ModelInputError(f"arm {arm} has not learned {int(rows.sum())} rows")
            xa, ra = x[rows], r[rows]
            out.A_[arm] -= xa.T @ xa
            out.b_[arm] -= ra @ xa
            out.n_[arm] -= int(rows.sum())
            out.sum_r2_[arm] = max(float(out.sum_r2_[arm] - ra @ ra), 0.0)
            out.refactor(int(arm))
            out.theta_[arm] = out.A_inv_[arm] @ out.b_[arm]
            out._set_noise(int(arm))
        return out

    # ----------------------------------------------------------- recalibrators
    def _key(self, arm: int) -> str:
        return str(arm) if self.config.per_arm else GLOBAL

    def _ready(self, fitted: dict[str, Any], arm: int) -> Any:
        recal = fitted.get(self._key(arm))
        if recal is None or recal.n_points_ < self.config.min_calibration_points:
            return None
        return recal

    def is_recalibrated(self) -> bool:
        """Whether any arm is scored from a recalibrated forecast now."""
        kind = self.reward_type()
        fitted: dict[str, Any] = self.calibrators_ if kind == "binary" else self.recalibrators_
        if kind is None:
            return False
        return any(self._ready(fitted, a) is not None for a in range(self.config.n_arms))

    def _continuous_width(self) -> _Width:
        """``m_R`` and ``c`` per arm (0 and 1 where no recalibrator is ready); cached."""
        if self._width is None:
            k = self.config.n_arms
            shift, width = np.zeros(k), np.ones(k)
            alpha = self.config.alpha
            clip = self.config.quantile_clip
            for arm in range(k):
                recal = self._ready(self.recalibrators_, arm)
                if recal is None:
                    continue
                z = norm.ppf(np.clip(recal.inverse(_GRID), clip, 1.0 - clip))
                shift[arm] = float(np.mean(z))
                if self.config.score == "quantile" and alpha > 0:
                    # measured at the Phi(max(alpha, 1)) quantile: nearer the median an
                    # isotonic map's steps decide the difference; Phi(a) must stay below 1
                    a = min(max(alpha, 1.0), _MAX_QUANTILE_Z)
                    q = float(norm.cdf(a))
                    level_clip = min(clip, 0.5 * (1.0 - q))  # the identity is never clipped
                    levels = np.array([0.5, q])
                    zq = norm.ppf(np.clip(recal.inverse(levels), level_clip, 1.0 - level_clip))
                    width[arm] = float(zq[1] - zq[0]) / a
                elif self.config.score != "mean":
                    width[arm] = float(np.std(z)) / _GRID_SD
            self._width = _Width(shift, width, alpha * width)
        return self._width

    def _invalidate(self) -> None:
        self._width = None
        self._binary_groups_cache = None

    # ----------------------------------------------------------------- scoring
    def score(self, contexts: ArrayLike) -> ArmScores:
        """Score every arm from the recalibrated forecast (module docstring)."""
        mean, lev = self.mean_and_leverage(contexts)
        sigma = self._sigma
        std = sigma * np.sqrt(lev)
        fstd = np.hypot(sigma, std)  # sigma sqrt(1 + lev)
        alpha = self.config.alpha
        kind = self.reward_type()
        if kind == "continuous" and self.recalibrators_:
            width = self._continuous_width()
            expected = mean + fstd * width.shift
            ucb = expected + width.alpha_width * std
        elif kind == "binary" and self.calibrators_:
            expected, ucb = self._binary_scores(mean, std, lev)
        else:
            expected = mean
            ucb = mean + alpha * std
        return ArmScores(mean=mean, std=std, ucb=ucb, expected=expected, forecast_std=fstd)

    def _binary_scores(
        self, mean: FloatArray, std: FloatArray, lev: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        alpha = self.config.alpha
        expected = mean.copy()
        ucb = mean + alpha * std
        for g, idx in self._binary_groups():
            mu = mean[idx]
            # the mean's posterior std under the noise the calibrated probabilities imply
            s = np.sqrt(lev[idx]) * g.noise_ if self.config.estimate_noise else std[idx]
            n = idx.size
            if self.config.score == "quantile":
                both = _extended(g, np.concatenate([mu, mu + alpha * s]))
                expected[idx], ucb[idx] = both[:n], both[n:]
            elif self.config.score == "mean":
                expected[idx] = _extended(g, mu)
                ucb[idx] = expected[idx] + alpha * s
            else:
                h = np.maximum(alpha * s, 1e-3)
                three = _extended(g, np.concatenate([mu, mu + h, mu - h]))
                slope = (three[n : 2 * n] - three[2 * n :]) / (2.0 * h)
                expected[idx] = three[:n]
                ucb[idx] = three[:n] + alpha * slope * s
        return expected, ucb

    def _binary_groups(self) -> list[tuple[ProbabilityCalibrator, Any]]:
        """The ready binary calibrators with the arms each scores (cached per swap)."""
        if self._binary_groups_cache is None:
            groups: dict[int, tuple[ProbabilityCalibrator, list[int]]] = {}
            for arm in range(self.config.n_arms):
                g = self._ready(self.calibrators_, arm)
                if g is not None:
                    groups.setdefault(id(g), (g, []))[1].append(arm)
            self._binary_groups_cache = [(g, np.array(arms)) for g, arms in groups.values()]
        return self._binary_groups_cache

    def effective_z(self, contexts: ArrayLike) -> FloatArray:
        """``(ucb_a - expected_a) / s_a`` per arm: the optimism in posterior standard
        deviations of the mean (``alpha`` for LinUCB and for a calibrated forecast)."""
        scores = self.score(contexts)
        assert scores.expected is not None  # noqa: S101 - always set by CalLinUCB.score
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (scores.ucb - scores.expected) / scores.std
        return np.where(scores.std > 0, z, self.config.alpha)

    def exploration_z(self, mean: FloatArray, std: FloatArray) -> FloatArray:
        """Continuous rewards: ``alpha c_a`` per arm (context-free); otherwise ``alpha``."""
        if self.reward_type() == "continuous" and self.recalibrators_:
            return self.config.alpha * self._continuous_width().width
        return np.full(self.config.n_arms, self.config.alpha)

    # ------------------------------------------------------------------ fitting
    def fit_recalibration(self, arms: ArrayLike, pit: ArrayLike) -> CalLinUCB:
        """Fit the continuous recalibrator(s) on PIT values of the predictive forecast of
        rewards the model had not learned; returns ``self``. With ``per_arm``, arms with fewer
        than 2 values get none."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        p = as_finite_array(pit, "pit", ndim=1)
        if arm_idx.shape != p.shape:
            raise ModelInputError("arms and pit must have the same length")
        fitted: dict[str, Recalibrator] = {}
        for key, rows in self._groups(arm_idx):
            if rows.sum() >= 2:
                recal = make_recalibrator(self.config.recalibrator, self.config.seed)
                fitted[key] = recal.fit(p[rows])
        self.recalibrators_ = fitted
        self._invalidate()
        return self

    def fit_binary_calibration(
        self, arms: ArrayLike, prob: ArrayLike, rewards: ArrayLike
    ) -> CalLinUCB:
        """Fit the 0/1-reward calibrator(s) on forecast probabilities ``clip(mu)`` and the
        observed rewards; returns ``self``. A group with a single outcome gets none."""
        arm_idx = np.asarray(arms, dtype=np.int64)
        p = np.clip(as_finite_array(prob, "prob", ndim=1), 0.0, 1.0)
        y = as_finite_array(rewards, "rewards", ndim=1)
        if not arm_idx.shape == p.shape == y.shape:
            raise ModelInputError("arms, prob and rewards must have the same length")
        fitted: dict[str, ProbabilityCalibrator] = {}
        for key, rows in self._groups(arm_idx):
            if rows.sum() >= 2 and np.unique(y[rows]).size == 2:
                g = make_probability_calibrator(self.config.binary_recalibrator)
                fitted[key] = g.fit(p[rows], y[rows])
        self.calibrators_ = fitted
        self._invalidate()
        return self

    def _groups(self, arm_idx: Any) -> list[tuple[str, Any]]:
        if self.config.per_arm:
            return [(str(int(a)), arm_idx == a) for a in np.unique(arm_idx)]
        return [(GLOBAL, np.ones(arm_idx.shape, dtype=bool))]

    def recalibrated_pit(self, arms: ArrayLike, pit: ArrayLike) -> FloatArray:
        """``R(p)`` for each continuous PIT value, with the recalibrator each arm is scored
        with (the identity where none is ready)."""
        return self._per_arm(self.recalibrators_, arms, as_finite_array(pit, "pit", ndim=1))

    def calibrated_probability(self, arms: ArrayLike, prob: ArrayLike) -> FloatArray:
        """``g(p)`` for each forecast probability (the identity where none is ready)."""
        p = np.clip(as_finite_array(prob, "prob", ndim=1), 0.0, 1.0)
        return self._per_arm(self.calibrators_, arms, p)

    def _per_arm(self, fitted: dict[str, Any], arms: ArrayLike, values: FloatArray) -> FloatArray:
        arm_idx = np.asarray(arms, dtype=np.int64)
        out = values.copy()
        for arm in np.unique(arm_idx):
            fitted_map = self._ready(fitted, int(arm))
            if fitted_map is not None:
                rows = arm_idx == arm
                out[rows] = fitted_map.transform(values[rows])
        return out

    # -------------------------------------------------------------- persistence
    def set_recalibrators(
        self,
        recalibrators: dict[str, Recalibrator],
        calibrators: dict[str, ProbabilityCalibrator] | None = None,
    ) -> CalLinUCB:
        """Swap in already fitted recalibrators (continuous, binary); returns ``self``."""
        self.recalibrators_ = dict(recalibrators)
        self.calibrators_ = dict(calibrators or {})
        self._invalidate()
        return self

    def recalibrator_state(self) -> dict[str, Any]:
        """The recalibrators' states: ``{"forecast", "continuous": {key: state}, "binary":
        {key: state}}`` with keys ``"global"`` or the arm index."""
        return {
            "forecast": FORECAST,
            "continuous": {k: r.to_state() for k, r in self.recalibrators_.items()},
            "binary": {k: g.to_state() for k, g in self.calibrators_.items()},
        }

    def load_recalibrator_state(self, state: dict[str, Any]) -> CalLinUCB:
        """Restore what ``recalibrator_state`` returned; returns ``self``.

        A state without ``"forecast": "predictive"`` comes from a version that calibrated the
        posterior of the mean (NOTES section 3): it is not loaded, and the policy is LinUCB
        until its next refit.
        """
        if state.get("forecast") != FORECAST:
            return self.set_recalibrators({}, {})
        self.recalibrators_ = {
            k: recalibrator_from_state(s) for k, s in dict(state.get("continuous", {})).items()
        }
        self.calibrators_ = {
            k: probability_calibrator_from_state(s)
            for k, s in dict(state.get("binary", {})).items()
        }
        self._invalidate()
        return self

    def to_state(self) -> dict[str, Any]:
        state = super().to_state()
        state["recalibrators"] = self.recalibrator_state()
        return state

    def regression_state(self) -> dict[str, Any]:
        state = super().regression_state()
        state["n_nonbinary"] = self.n_nonbinary_
        return state

    def load_state(self, state: dict[str, Any]) -> Self:
        super().load_state(state)
        self.n_nonbinary_ = int(state.get("n_nonbinary", -1))  # -1: unknown (continuous)
        self.noise_var_ = np.array([self._noise_var(a) for a in range(self.config.n_arms)])
        self._sigma = np.sqrt(self.noise_var_)
        self.load_recalibrator_state(dict(state.get("recalibrators", {})))
        return self


def _extended(g: ProbabilityCalibrator, y: FloatArray) -> FloatArray:
    """``g(clip(y)) + (y - clip(y))``: the calibration map on [0, 1], continued with slope 1
    beyond it, so the identity map gives back ``y`` exactly."""
    p = np.clip(y, 0.0, 1.0)
    return np.asarray(g.transform(p) + (y - p), dtype=np.float64)
