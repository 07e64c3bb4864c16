"""The frozen configurations of the bandit policies: ``LinUCBConfig`` and ``CalLinUCBConfig``.

Each validates its values when made (``ModelInputError``); the policies read nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from caldec.models.calibration.probability import BinaryCalibratorKind
from caldec.models.calibration.recalibrators import RECALIBRATOR_KINDS, RecalibratorKind
from caldec.models.errors import ModelInputError

RewardType = Literal["auto", "continuous", "binary"]
ScoreForm = Literal["scaled", "quantile", "mean"]
MAX_SHARED_FEATURES = 2048  # d * m of a hybrid model: its A0 is 32 MB of float64 at most


@dataclass(frozen=True)
class LinUCBConfig:
    """Parameters of a disjoint LinUCB policy.

    Parameters
    ----------
    n_arms, n_features
        Number of arms ``K`` and context dimension ``d``.
    alpha
        Exploration width: the score is ``mu + alpha * std``.
    ridge
        ``lambda`` of the ridge prior ``A = lambda * I``.
    estimate_noise
        Scale ``std`` by the per-arm residual standard deviation ``sigma_hat`` (``noise_var``).
    noise_prior_weight
        ``nu_0``: pseudo-observations of the prior noise variance 1 in ``sigma_hat^2``.
    refactor_every
        Recompute ``A^-1`` from ``A`` by Cholesky after this many rank-1 updates of an arm.
    n_arm_features
        ``m``: 0 for disjoint arms (``LinUCB``); at least 1 for arms described by ``m``
        features, with a shared part over the context crossed with them
        (``models.bandits.hybrid``).
    """

    n_arms: int
    n_features: int
    alpha: float = 1.0
    ridge: float = 1.0
    estimate_noise: bool = False
    refactor_every: int = 256
    noise_prior_weight: float = 2.0
    n_arm_features: int = 0

    def __post_init__(self) -> None:
        if self.n_arms < 1:
            raise ModelInputError("n_arms must be at least 1")
        if self.n_features < 1:
            raise ModelInputError("n_features must be at least 1")
        if not np.isfinite(self.alpha) or self.alpha < 0:
            raise ModelInputError("alpha must be finite and non-negative")
        if not np.isfinite(self.ridge) or self.ridge <= 0:
            raise ModelInputError("ridge must be finite and positive")
        if self.refactor_every < 1:
            raise ModelInputError("refactor_every must be at least 1")
        if not math.isfinite(self.noise_prior_weight) or self.noise_prior_weight <= 0:
            raise ModelInputError("noise_prior_weight must be finite and positive")
        if self.n_arm_features < 0:
            raise ModelInputError("n_arm_features must be at least 0")
        if self.n_features * self.n_arm_features > MAX_SHARED_FEATURES:
            raise ModelInputError(
                f"n_features * n_arm_features must be at most {MAX_SHARED_FEATURES} (the shared "
                "part's matrix is that many numbers square)"
            )


@dataclass(frozen=True)
class CalLinUCBConfig(LinUCBConfig):
    """LinUCB parameters plus the forecast and recalibration ones.

    Parameters
    ----------
    recalibrator
        Continuous rewards: ``"isotonic"`` (Kuleshov et al., 2018), ``"sigmoid-logit"`` (the
        paper's MuJoCo sigmoid layer, on ``logit(p)``) or ``"sigmoid"`` (the MuJoCo code's
        sigmoid on the raw PIT).
    binary_recalibrator
        0/1 rewards: ``"platt"`` (paper section 2.3) or ``"isotonic"``.
    reward_type
        ``"continuous"``, ``"binary"``, or ``"auto"``: binary once ``auto_binary_after`` rewards
        have arrived and every one was 0 or 1, continuous from the first other value on (for
        good). Until it is decided no recalibrator is fit and the policy is LinUCB.
    score
        How the score is made from the recalibrated forecast (``models.bandits.callinucb``).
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
        if self.recalibrator not in RECALIBRATOR_KINDS:
            raise ModelInputError(f"recalibrator must be one of {', '.join(RECALIBRATOR_KINDS)}")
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
