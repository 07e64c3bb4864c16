"""A served bandit policy's configuration, in one frozen object: ``PolicyConfig``.

It holds every parameter of ``POST /policies`` (the model's, the serving and exploration rules,
the reward rules and the input bounds) with its default, written here once; checks them
(``ModelInputError``); and is the one reader and writer of the stored form (``from_stored``,
``to_stored``). The HTTP schema (``service/bandits/schemas.py``) takes its defaults from here
and keeps only what is HTTP; the server's runtime, the in-process benchmark runner and the
offline evaluation all build their model and rules from it (``new_model``, ``serving_rules``,
``reward_rules``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, get_args

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.config import RewardType, ScoreForm
from caldec.models.bandits.exploration import Exploration, ExplorationKind
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.bandits.serving import Calibration, RefitMode, ServingRules
from caldec.models.calibration.probability import BinaryCalibratorKind
from caldec.models.calibration.recalibrators import RecalibratorKind
from caldec.models.errors import ModelInputError

Algorithm = Literal["linucb", "callinucb"]
MultipleRewards = Literal["earliest", "sum"]
ALGORITHMS: tuple[str, ...] = get_args(Algorithm)

# [ours] a reward's square must stay finite (the noise estimate sums r^2): +-1e12 is far beyond
# any reward in practice and keeps every sum exact enough
MAX_REWARD = 1e12
# [ours] the largest |context value| a policy may set as its feature_bound: with |x| <= 1e30 and
# d <= 2000 one update adds at most 2e63 to an arm's mass, far below models.bandits.linucb.SAFE_MASS
MAX_FEATURE_BOUND = 1e30
DEFAULT_FEATURE_BOUND = 1e9
MAX_MATRIX_ENTRIES = 4_000_000  # K * d * d: 32 MB of float64 per matrix stack
# thompson: draws * K floats per decision (40 MB of float64 at most)
MAX_THOMPSON_CELLS = 5_000_000

# Each default is written once, where the piece it configures lives: the model's in
# models/bandits/config.py, the serving and exploration rules' in serving.py and
# exploration.py; a policy's own (the input bounds, the reward rules, the algorithm-dependent
# ones) here.
_MODEL: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(CalLinUCBConfig)}
_SERVING = ServingRules()

# [ours] what a policy stored before these parameters existed is read with (new policies get
# the algorithm's defaults instead: ``PolicyConfig.__post_init__``); migration 0005 wrote the
# rest into the stored parameters
_STORED_BEFORE: dict[str, Any] = {
    "estimate_noise": _MODEL["estimate_noise"],
    "calibration_fraction": _SERVING.calibration_fraction,
}
# the lifecycle's state, stored beside the parameters once it has been set
_STATE = ("archived", "retired_arms")


@dataclass(frozen=True)
class PolicyConfig:
    """Every parameter of a served policy (README, "Policies"; comments in the HTTP schema).

    ``estimate_noise`` and ``calibration_fraction`` left ``None`` take the algorithm's
    defaults: the noise estimate and a 20% holdout share for CalLinUCB, neither for LinUCB.
    """

    algorithm: Algorithm = "linucb"
    # the model (models.bandits.config)
    alpha: float = _MODEL["alpha"]
    ridge: float = _MODEL["ridge"]
    estimate_noise: bool | None = None
    refactor_every: int = _MODEL["refactor_every"]
    recalibrator: RecalibratorKind = _MODEL["recalibrator"]
    reward_type: RewardType = _MODEL["reward_type"]
    binary_recalibrator: BinaryCalibratorKind = _MODEL["binary_recalibrator"]
    score: ScoreForm = _MODEL["score"]
    per_arm: bool = _MODEL["per_arm"]
    min_calibration_points: int = _MODEL["min_calibration_points"]
    quantile_clip: float = _MODEL["quantile_clip"]
    seed: int = _SERVING.seed
    # the input bounds
    feature_bound: float = DEFAULT_FEATURE_BOUND
    reward_range: tuple[float, float] = (-MAX_REWARD, MAX_REWARD)
    # how it learns and recalibrates (models.bandits.serving)
    calibration: Calibration = _SERVING.calibration
    calibration_fraction: float | None = None
    refit_every_n: int = _SERVING.refit_every_n
    refit_every_seconds: float = _SERVING.refit_every_seconds
    refit_mode: RefitMode = _SERVING.refit_mode
    calibration_eval_fraction: float = _SERVING.calibration_eval_fraction
    calibration_window: int = _SERVING.calibration_window
    # the reward rules (``RewardRules``)
    reward_window_seconds: float | None = None
    default_reward: float | None = None
    multiple_rewards: MultipleRewards = "earliest"
    # how a decision is drawn from the scores (models.bandits.exploration)
    exploration: ExplorationKind = _SERVING.exploration.kind
    epsilon: float = _SERVING.exploration.epsilon
    temperature: float = _SERVING.exploration.temperature
    thompson_draws: int = _SERVING.exploration.draws
    # named features, as stored: [{"name", "type", "vocabulary", "buckets"}, ...]
    features: tuple[Mapping[str, Any], ...] | None = None
    # the lifecycle's state (``None``: never set, and not written)
    archived: bool | None = None
    retired_arms: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ModelInputError(f"algorithm must be one of {', '.join(ALGORITHMS)}")
        calibrated = self.algorithm == "callinucb"
        if self.estimate_noise is None:
            object.__setattr__(self, "estimate_noise", calibrated)
        if self.calibration_fraction is None:
            object.__setattr__(self, "calibration_fraction", 0.2 if calibrated else 0.0)
        object.__setattr__(self, "reward_range", tuple(float(v) for v in self.reward_range))
        if self.retired_arms is not None:
            object.__setattr__(self, "retired_arms", tuple(self.retired_arms))
        if self.features is not None:
            object.__setattr__(self, "features", tuple(dict(f) for f in self.features))
        self._check_choices()
        self._check_reward_rules()
        self.model_config(1, 1)  # the model's and the exploration rule's own checks
        self.exploration_rule()

    def _check_choices(self) -> None:
        choices = {
            "calibration": get_args(Calibration),
            "refit_mode": get_args(RefitMode),
            "multiple_rewards": get_args(MultipleRewards),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ModelInputError(f"{name} must be one of {', '.join(allowed)}")
        fraction = float(self.calibration_fraction or 0.0)
        if not 0.0 <= fraction <= 0.9:
            raise ModelInputError("calibration_fraction must be in [0, 0.9]")
        if not 0.0 < self.calibration_eval_fraction < 1.0:
            raise ModelInputError("calibration_eval_fraction must be in (0, 1)")
        if self.refit_every_n < 1 or self.calibration_window < 1:
            raise ModelInputError("refit_every_n and calibration_window must be at least 1")
        if not (math.isfinite(self.refit_every_seconds) and self.refit_every_seconds > 0):
            raise ModelInputError("refit_every_seconds must be finite and positive")
        if not (math.isfinite(self.feature_bound) and 0 < self.feature_bound <= MAX_FEATURE_BOUND):
            raise ModelInputError(f"feature_bound must be in (0, {MAX_FEATURE_BOUND:g}]")

    def _check_reward_rules(self) -> None:
        binary = self.reward_type == "binary"
        window, default = self.reward_window_seconds, self.default_reward
        if window is not None and not (math.isfinite(window) and window > 0):
            raise ModelInputError("reward_window_seconds must be finite and positive")
        if window is None and default is not None:
            raise ModelInputError(
                "default_reward needs reward_window_seconds (when would it apply?)"
            )
        if binary and default not in (None, 0.0, 1.0):
            raise ModelInputError("a binary policy's default_reward must be 0 or 1")
        if binary and self.multiple_rewards == "sum":
            raise ModelInputError("a binary policy cannot add rewards up (a sum of 0/1 is not 0/1)")
        low, high = self.reward_range
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ModelInputError("reward_range must be [low, high] with low < high")
        if default is not None and not low <= default <= high:
            raise ModelInputError("default_reward must lie in reward_range")
        if binary and not (low <= 0.0 and high >= 1.0):
            raise ModelInputError("a binary policy's reward_range must contain 0 and 1")
        if window is None and self.multiple_rewards == "sum":
            raise ModelInputError(
                "multiple_rewards='sum' needs reward_window_seconds (when to add up)"
            )

    def check_shape(self, n_arms: int, n_features: int) -> None:
        """The memory bounds of a policy with ``n_arms`` arms of ``n_features`` features."""
        if self.exploration == "thompson" and n_arms * self.thompson_draws > MAX_THOMPSON_CELLS:
            raise ModelInputError(
                f"arms x thompson_draws must be at most {MAX_THOMPSON_CELLS} (the draws of "
                f"one decision are held in memory; here {n_arms} x {self.thompson_draws}): "
                "lower thompson_draws"
            )
        if n_arms * n_features**2 > MAX_MATRIX_ENTRIES:
            raise ModelInputError(
                f"arms x n_features^2 must be at most {MAX_MATRIX_ENTRIES} (memory bound)"
            )

    # -- the stored form ---------------------------------------------------------------------

    @classmethod
    def from_stored(cls, algorithm: str, stored: Mapping[str, Any]) -> PolicyConfig:
        """A stored policy's configuration: the keys it has, the defaults for the ones a policy
        stored before them lacks, and no other key (one a newer version wrote is ignored)."""
        known = {f.name for f in dataclasses.fields(cls)} - {"algorithm"}
        given = {**_STORED_BEFORE, **{k: v for k, v in stored.items() if k in known}}
        for key in ("reward_range", "features", "retired_arms"):
            if isinstance(given.get(key), list):
                given[key] = tuple(given[key])
        return cls(algorithm=algorithm, **given)  # type: ignore[arg-type]

    def to_stored(self) -> dict[str, Any]:
        """The stored form (JSON): every parameter, and the lifecycle's state once set."""
        stored = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "algorithm" and f.name not in _STATE
        }
        stored["reward_range"] = list(self.reward_range)
        stored["features"] = None if self.features is None else [dict(f) for f in self.features]
        if self.archived is not None:
            stored["archived"] = self.archived
        if self.retired_arms is not None:
            stored["retired_arms"] = list(self.retired_arms)
        return stored

    def replace(self, **changes: Any) -> PolicyConfig:
        return dataclasses.replace(self, **changes)

    # -- what it builds ----------------------------------------------------------------------

    def model_config(self, n_arms: int, n_features: int) -> LinUCBConfig:
        """The model's frozen configuration (``CalLinUCBConfig`` for CalLinUCB)."""
        shared: dict[str, Any] = {
            "n_arms": n_arms,
            "n_features": n_features,
            "alpha": float(self.alpha),
            "ridge": float(self.ridge),
            "estimate_noise": bool(self.estimate_noise),
            "refactor_every": int(self.refactor_every),
        }
        if self.algorithm == "linucb":
            return LinUCBConfig(**shared)
        return CalLinUCBConfig(
            **shared,
            recalibrator=self.recalibrator,
            binary_recalibrator=self.binary_recalibrator,
            reward_type=self.reward_type,
            score=self.score,
            per_arm=bool(self.per_arm),
            min_calibration_points=int(self.min_calibration_points),
            quantile_clip=float(self.quantile_clip),
            seed=int(self.seed),
        )

    def new_model(self, n_arms: int, n_features: int) -> LinUCB:
        """A fresh model: ``CalLinUCB`` or ``LinUCB``."""
        config = self.model_config(n_arms, n_features)
        return CalLinUCB(config) if isinstance(config, CalLinUCBConfig) else LinUCB(config)

    def exploration_rule(self) -> Exploration:
        return Exploration(
            kind=self.exploration,
            epsilon=float(self.epsilon),
            temperature=float(self.temperature),
            draws=int(self.thompson_draws),
        )

    def serving_rules(self) -> ServingRules:
        return ServingRules(
            calibration=self.calibration,
            calibration_fraction=float(self.calibration_fraction or 0.0),
            calibration_window=int(self.calibration_window),
            calibration_eval_fraction=float(self.calibration_eval_fraction),
            refit_every_n=int(self.refit_every_n),
            refit_every_seconds=float(self.refit_every_seconds),
            refit_mode=self.refit_mode,
            seed=int(self.seed),
            exploration=self.exploration_rule(),
        )

    def reward_rules(self) -> RewardRules:
        low, high = self.reward_range
        return RewardRules(
            window=self.reward_window_seconds,
            default=self.default_reward,
            combine=self.multiple_rewards,
            low=low,
            high=high,
            binary=self.reward_type == "binary",
            feature_bound=float(self.feature_bound),
        )


@dataclass(frozen=True)
class RewardRules:
    """A policy's reward semantics (see the README, "Reward windows").

    ``window``: seconds after a decision within which its reward is learned (``None``: no
    window, every reward is learned whenever it arrives). ``default``: the reward learned for an
    event that got none within the window (``None``: nothing is learned). ``combine``:
    ``earliest`` (the first reward counts; a different later value is refused) or ``sum`` (the
    rewards that arrive within the window are added up when it closes).
    """

    window: float | None = None
    default: float | None = None
    combine: str = "earliest"
    low: float = -MAX_REWARD
    high: float = MAX_REWARD
    binary: bool = False
    feature_bound: float = DEFAULT_FEATURE_BOUND

    def reward_error(self, value: float) -> str | None:
        """Why ``value`` may not be this policy's reward, or ``None``."""
        if self.binary and value not in (0.0, 1.0):
            return f"takes 0/1 rewards (reward_type 'binary'), got {value!r}"
        if not self.low <= value <= self.high:
            return f"takes rewards in reward_range [{self.low}, {self.high}], got {value!r}"
        return None
