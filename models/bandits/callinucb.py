"""CalLinUCB: LinUCB scored from a *recalibrated reward forecast* (docs/paper-notes.md, section 3).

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
  ``c_a = z_q - z_0.5`` with ``z_l = Phi^-1(R^-1(l))`` and ``q = Phi(1)``: how far the
  recalibrated one-sd quantile of a reward lies above its median, in the forecast's units
  [ours: at one sd whatever alpha. Closer to the median an isotonic map's steps, not the
  spread, decide the difference (docs/table1 measured the collapse); further out the
  ``quantile_clip`` cuts it: read at ``Phi(alpha)``, a forecast ``c`` times too narrow put that
  quantile at PIT ``Phi(c alpha)``, so the width was capped at ``3.72 / alpha``. Now ``c`` is
  capped at 3.72 (``quantile_clip`` 1e-4) at every alpha].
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

Module layout: the configuration is ``models.bandits.config.CalLinUCBConfig``; the recalibrators
(fitting, per-arm maps, the widths they imply, their state) are
``models.bandits.recalibration.WithRecalibrators``; this module scores with them.
"""

from __future__ import annotations

import math
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.config import CalLinUCBConfig, RewardType, ScoreForm
from caldec.models.bandits.linucb import ArmScores, ThompsonTransform
from caldec.models.bandits.recalibration import FORECAST, GLOBAL, WithRecalibrators
from caldec.models.calibration.metrics import gaussian_pit
from caldec.models.calibration.probability import ProbabilityCalibrator
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

__all__ = ["FORECAST", "GLOBAL", "CalLinUCB", "CalLinUCBConfig", "RewardType", "ScoreForm"]


class CalLinUCB(WithRecalibrators):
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
        self.noise_var_: FloatArray = np.ones(config.n_arms)
        self._sigma: FloatArray = np.ones(config.n_arms)  # sqrt(noise_var_), for the hot path

    # --------------------------------------------------------------- forecast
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
        out = type(self)(self.config)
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
            out._solve_arm(int(arm))
        out._rows_taken_out()
        return out

    def _solve_arm(self, arm: int) -> None:
        """Arm ``arm``'s regression anew from its ``A`` and ``b`` (rows were taken out)."""
        self.refactor(arm)
        self.theta_[arm] = self.A_inv_[arm] @ self.b_[arm]
        self._set_noise(arm)

    def _rows_taken_out(self) -> None:
        """What depends on every arm, once ``without`` has taken rows out (nothing here)."""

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

    def thompson_draws(self, contexts: ArrayLike, n: int, rng: np.random.Generator) -> FloatArray:
        """``n`` draws ``(n, K)`` of each arm's mean reward from its *recalibrated* posterior.

        Continuous: ``expected_a + s_a (t - m_R)`` with ``t = Phi^-1(R^-1(Phi(z)))``,
        ``z ~ N(0, 1)``: the posterior of the mean takes the shape and width the recalibrator
        found in the forecast's errors (rewards that spread ``c`` times wider than forecast
        widen it ``c`` times, as ``score="quantile"`` widens the bound). Binary:
        ``g(mu_a + s_a z)``, the calibrated probability at a draw of the mean. With an identity
        recalibrator, or none yet, both are LinUCB's ``N(mu_a, s_a^2)``.
        """
        mean, lev = self.mean_and_leverage(contexts)
        std = self._sigma * np.sqrt(lev)
        z = rng.standard_normal((int(n), mean.shape[0]))
        kind = self.reward_type()
        if kind == "continuous" and self.recalibrators_:
            width = self._continuous_width()
            expected = mean + np.hypot(self._sigma, std) * width.shift
            return expected + std * (self.recalibrated_normal(z) - width.shift)
        draws = mean + std * z
        if kind == "binary" and self.calibrators_:
            for g, idx in self._binary_groups():
                s = np.sqrt(lev[idx]) * g.noise_ if self.config.estimate_noise else std[idx]
                draws[:, idx] = _extended(g, (mean[idx] + s * z[:, idx]).ravel()).reshape(
                    z.shape[0], idx.size
                )
        return draws

    def thompson_transform(
        self, contexts: ArrayLike, scores: ArmScores | None = None
    ) -> ThompsonTransform | None:
        """Each arm's draw as ``c + s T(z)`` with ``z ~ N(0, 1)`` (``thompson_draws``), for the
        exact probability of the argmax; ``None`` for calibrated 0/1 rewards (a calibration map
        may be flat, so draws tie: their probability stays a Monte-Carlo estimate). ``scores``
        of the same contexts, when at hand, save scoring the arms again."""
        kind = self.reward_type()
        if kind == "binary" and self.calibrators_:
            return None
        if scores is not None and scores.expected is not None:
            mean, std, expected = scores.mean, scores.std, scores.expected
        else:
            mean, lev = self.mean_and_leverage(contexts)
            std = self._sigma * np.sqrt(lev)
            expected = None
        if kind == "continuous" and self.recalibrators_:
            width = self._continuous_width()
            if expected is None:
                expected = mean + np.hypot(self._sigma, std) * width.shift
            rows, nodes, cdfs, maps = self.thompson_tables()
            return ThompsonTransform(
                expected - std * width.shift, std, self.draw_tables(), rows, nodes, cdfs, maps
            )
        return ThompsonTransform(mean, std, [])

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

    def effective_z(self, contexts: ArrayLike) -> FloatArray:
        """``(ucb_a - expected_a) / s_a`` per arm: the optimism in posterior standard
        deviations of the mean (``alpha`` for LinUCB and for a calibrated forecast)."""
        scores = self.score(contexts)
        assert scores.expected is not None  # noqa: S101 - always set by CalLinUCB.score
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (scores.ucb - scores.expected) / scores.std
        return np.where(scores.std > 0, z, self.config.alpha)

    def exploration_z(self) -> FloatArray:
        """Continuous rewards: ``alpha c_a`` per arm (context-free); otherwise ``alpha``."""
        if self.reward_type() == "continuous" and self.recalibrators_:
            return self.config.alpha * self._continuous_width().width
        return super().exploration_z()

    # -------------------------------------------------------------- persistence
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
