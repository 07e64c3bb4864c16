"""The recalibrators of CalLinUCB's predictive forecast: which reward type they apply to,
fitting them, applying them per arm, the widths they imply, and their state.

What is fit on what, and how the scores use it: the docstring of ``models.bandits.callinucb``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import ndtr, ndtri

from caldec.models.bandits.config import CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.quadrature import NODES, PHI_U, U_GRID
from caldec.models.calibration.probability import (
    ProbabilityCalibrator,
    make_probability_calibrator,
    probability_calibrator_from_state,
)
from caldec.models.calibration.recalibrators import (
    Recalibrator,
    make_recalibrator,
    recalibrator_from_state,
)
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray
from caldec.models.validation import as_finite_array

GLOBAL = "global"
FORECAST = "predictive"  # stored with every recalibrator state; older states are not loaded
_GRID = (np.arange(4000) + 0.5) / 4000  # quadrature points of U(0, 1) for m_R and s_R
_GRID_SD = float(np.std(ndtri(_GRID)))  # what the identity map gives (0.9998, not 1)
_WIDTH_LEVEL = float(ndtr(1.0))  # where the quantile score's width is read: Phi(1)
# where a recalibrated forecast's quantiles are tabulated for Thompson draws (standard units)
Z_GRID = np.linspace(-6.0, 6.0, 1201)
# [ours] Thompson draws clip R^-1(u) here, not at quantile_clip: the draws need the tails (a
# 3x overconfident forecast's 2.6-sigma draw is Phi^-1(1e-15)); near 1 a float holds no more
_DRAW_CLIP = 1e-15


@dataclass(frozen=True)
class _Width:
    """What a continuous recalibrator does to the forecast: mean shift ``m`` and width ``c``
    (both per arm, in units of the forecast's standard deviation)."""

    shift: FloatArray
    width: FloatArray
    alpha_width: FloatArray  # alpha * width, for the hot path


class WithRecalibrators(LinUCB):
    """LinUCB with the recalibrators of its predictive forecast; ``CalLinUCB`` scores with them."""

    config: CalLinUCBConfig

    def __init__(self, config: CalLinUCBConfig) -> None:
        super().__init__(config)
        self.recalibrators_: dict[str, Recalibrator] = {}
        self.calibrators_: dict[str, ProbabilityCalibrator] = {}
        self.n_nonbinary_ = 0
        self._width: _Width | None = None
        self._binary_groups_cache: list[tuple[ProbabilityCalibrator, Any]] | None = None
        self._quantiles: list[tuple[FloatArray, Any]] | None = None
        self._cdfs: tuple[Any, FloatArray, FloatArray, FloatArray] | None = None

    def reward_type(self) -> Literal["continuous", "binary"] | None:
        """The reward type the forecast uses; ``None`` while ``auto`` has not decided."""
        if self.config.reward_type != "auto":
            return self.config.reward_type
        if self.n_nonbinary_ != 0:  # -1: a state from before reward types (continuous)
            return "continuous"
        if int(self.n_.sum()) >= self.config.auto_binary_after:
            return "binary"
        return None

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
                z = ndtri(np.clip(recal.inverse(_GRID), clip, 1.0 - clip))
                shift[arm] = float(np.mean(z))
                if self.config.score == "quantile" and alpha > 0:
                    # measured one forecast sd above the median, whatever alpha: nearer the
                    # median an isotonic map's steps decide the difference, and further out
                    # the quantile_clip would (a forecast c times too narrow puts the
                    # Phi(alpha) quantile at PIT Phi(c alpha), past 1 - clip for c alpha > 3.7)
                    level_clip = min(clip, 0.5 * (1.0 - _WIDTH_LEVEL))  # never the identity
                    levels = np.array([0.5, _WIDTH_LEVEL])
                    zq = ndtri(np.clip(recal.inverse(levels), level_clip, 1.0 - level_clip))
                    width[arm] = float(zq[1] - zq[0])
                elif self.config.score != "mean":
                    width[arm] = float(np.std(z)) / _GRID_SD
            self._width = _Width(shift, width, alpha * width)
        return self._width

    def recalibrated_normal(self, z: FloatArray) -> FloatArray:
        """Map standard-normal draws ``z`` (``(n, K)``) through each arm's recalibrator:
        ``Phi^-1(R_a^-1(Phi(z)))``, a draw of the recalibrated forecast in the forecast's own
        standard deviations (``z`` itself where no recalibrator is ready). Tabulated once per
        swap on ``Z_GRID`` and interpolated, one ``np.interp`` per distinct recalibrator."""
        if not self.recalibrators_ or self.reward_type() != "continuous":
            return z
        out = z.copy()
        for t, arms in self.draw_tables():
            out[:, arms] = np.interp(z[:, arms], Z_GRID, t)
        return out

    def draw_tables(self) -> list[tuple[FloatArray, Any]]:
        """``(t, arms)`` per distinct ready recalibrator: ``t = Phi^-1(R^-1(Phi(Z_GRID)))``,
        the map ``recalibrated_normal`` interpolates (empty without a continuous one)."""
        if not self.recalibrators_ or self.reward_type() != "continuous":
            return []
        if self._quantiles is None:
            clip = _DRAW_CLIP
            levels = ndtr(Z_GRID)
            groups: dict[int, tuple[FloatArray, list[int]]] = {}
            for arm in range(self.config.n_arms):
                recal = self._ready(self.recalibrators_, arm)
                if recal is not None:
                    if id(recal) not in groups:
                        t = ndtri(np.clip(recal.inverse(levels), clip, 1.0 - clip))
                        groups[id(recal)] = (np.asarray(t, dtype=np.float64), [])
                    groups[id(recal)][1].append(arm)
            self._quantiles = [(t, np.array(arms)) for t, arms in groups.values()]
        return self._quantiles

    def thompson_tables(self) -> tuple[Any, FloatArray, FloatArray, FloatArray]:
        """``(rows, nodes, cdfs, maps)`` for the exact Thompson probability: arm ``a``'s draw
        map at the quadrature nodes is ``nodes[rows[a]]``, its CDF on ``U_GRID`` is row
        ``rows[a]`` of ``cdfs`` and its map on ``Z_GRID`` row ``rows[a]`` of ``maps`` (row 0: the
        identity, for arms without a ready recalibrator). Cached per swap."""
        if self._cdfs is None:
            k = self.config.n_arms
            rows = np.zeros(k, dtype=np.intp)
            nodes, cdfs, maps = [NODES], [PHI_U], [Z_GRID]
            for t, arms in self.draw_tables():
                rows[np.asarray(arms).ravel()] = len(cdfs)
                nodes.append(np.interp(NODES, Z_GRID, t))
                cdfs.append(ndtr(np.interp(U_GRID, t, Z_GRID, left=-40.0, right=40.0)))
                maps.append(t)
            self._cdfs = (rows, np.vstack(nodes), np.vstack(cdfs).ravel(), np.vstack(maps))
        return self._cdfs

    def _invalidate(self) -> None:
        self._width = None
        self._binary_groups_cache = None
        self._quantiles = None
        self._cdfs = None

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

    # ------------------------------------------------------------------ fitting
    def fit_recalibration(self, arms: ArrayLike, pit: ArrayLike) -> Self:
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

    def fit_binary_calibration(self, arms: ArrayLike, prob: ArrayLike, rewards: ArrayLike) -> Self:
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
    ) -> Self:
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

    def load_recalibrator_state(self, state: dict[str, Any]) -> Self:
        """Restore what ``recalibrator_state`` returned; returns ``self``.

        A state without ``"forecast": "predictive"`` comes from a version that calibrated the
        posterior of the mean (docs/paper-notes.md, section 3): it is not loaded, and the policy
        is LinUCB until its next refit.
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
