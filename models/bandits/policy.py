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
from caldec.models.bandits.hybrid import MAX_MAGNITUDE, HybridLinUCB
from caldec.models.bandits.hybrid_callinucb import HybridCalLinUCB
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.bandits.serving import Calibration, RefitMode, ServingRules
from caldec.models.calibration.probability import BinaryCalibratorKind
from caldec.models.calibration.recalibrators import RecalibratorKind
from caldec.models.errors import ModelInputError

Algorithm = Literal["linucb", "callinucb"]
Model = Literal["disjoint", "hybrid"]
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
# a hybrid policy's arm features are stored with its parameters: at most this many numbers
MAX_ARM_FEATURE_NUMBERS = 200_000
MAX_ARM_FEATURES = 256  # m, per arm

# Each default is written once, where the piece it configures lives: the model's in
# models/bandits/config.py, the serving and exploration rules' in serving.py and
# exploration.py; a policy's own (the input bounds, the reward rules, the algorithm-dependent
# ones) here.
_MODEL: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(CalLinUCBConfig)}
_SERVING = ServingRules()

# The bounds of each numeric parameter, as pydantic's Field takes them: the HTTP schema reads
# them from here and PolicyConfig checks them, so every way in (HTTP, the in-process runs, the
# offline evaluation) refuses the same values.
BOUNDS: dict[str, dict[str, Any]] = {
    "alpha": {"ge": 0.0, "le": 100.0},
    "ridge": {"ge": 1e-6, "le": 1e6},
    "refactor_every": {"ge": 1, "le": 100_000},
    "min_calibration_points": {"ge": 2, "le": 1_000_000},
    "quantile_clip": {"gt": 0.0, "lt": 0.5},
    "seed": {"ge": 0, "le": 2**31 - 1},
    "feature_bound": {"gt": 0.0, "le": MAX_FEATURE_BOUND},
    "calibration_fraction": {"ge": 0.0, "le": 0.9},
    "refit_every_n": {"ge": 1, "le": 10_000_000},
    "refit_every_seconds": {"gt": 0.0},
    "calibration_eval_fraction": {"gt": 0.0, "lt": 1.0},
    "calibration_window": {"ge": 10, "le": 1_000_000},
    "reward_window_seconds": {"gt": 0.0, "le": 30 * 86400.0},
    "epsilon": {"ge": 0.0, "le": 1.0},
    "temperature": {"gt": 0.0, "le": 1e12},
    "thompson_draws": {"ge": 10, "le": 100_000},
}
_OPS = {"ge": (float.__ge__, ">="), "gt": (float.__gt__, ">"), "le": (float.__le__, "<="),
        "lt": (float.__lt__, "<")}  # fmt: skip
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
    # disjoint: a regression per arm. hybrid (models.bandits.hybrid): arms described by
    # arm_features, one row of m numbers per arm in the policy's arm order, and a shared part
    model: Model = "disjoint"
    arm_features: tuple[tuple[float, ...], ...] | None = None
    # the lifecycle's state (``None``: never set, and not written)
    archived: bool | None = None
    retired_arms: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self._resolve()
        if self.algorithm not in ALGORITHMS:
            raise ModelInputError(f"algorithm must be one of {', '.join(ALGORITHMS)}")
        self._check_bounds()
        self._check_reward_rules()
        self._check_arm_features()
        self.model_config(1, 1)  # the model's and the exploration rule's own checks
        self.exploration_rule()

    def _resolve(self) -> None:
        """The algorithm's defaults where ``None`` was given, sequences as tuples."""
        calibrated = self.algorithm == "callinucb"
        if self.estimate_noise is None:
            object.__setattr__(self, "estimate_noise", calibrated)
        if self.calibration_fraction is None:
            object.__setattr__(self, "calibration_fraction", 0.2 if calibrated else 0.0)
        object.__setattr__(self, "reward_range", tuple(self.reward_range))
        if self.retired_arms is not None:
            object.__setattr__(self, "retired_arms", tuple(self.retired_arms))
        if self.features is not None:
            object.__setattr__(self, "features", tuple(dict(f) for f in self.features))
        if self.arm_features is not None:
            try:
                rows = tuple(tuple(float(v) for v in row) for row in self.arm_features)
            except (TypeError, ValueError):
                raise ModelInputError("arm_features must be rows of numbers, one per arm") from None
            object.__setattr__(self, "arm_features", rows)

    def _check_bounds(self) -> None:
        choices = {
            "calibration": get_args(Calibration),
            "refit_mode": get_args(RefitMode),
            "multiple_rewards": get_args(MultipleRewards),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ModelInputError(f"{name} must be one of {', '.join(allowed)}")
        for name, bounds in BOUNDS.items():
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ModelInputError(f"{name} must be a number")
            if not math.isfinite(value):
                raise ModelInputError(f"{name} must be finite")
            for op, bound in bounds.items():
                holds, sign = _OPS[op]
                if not holds(float(value), float(bound)):
                    raise ModelInputError(f"{name} must be {sign} {bound:g}")

    def _check_reward_rules(self) -> None:
        binary = self.reward_type == "binary"
        window, default = self.reward_window_seconds, self.default_reward
        if window is None and default is not None:
            raise ModelInputError(
                "default_reward needs reward_window_seconds (when would it apply?)"
            )
        if binary and default not in (None, 0.0, 1.0):
            raise ModelInputError("a binary policy's default_reward must be 0 or 1")
        if binary and self.multiple_rewards == "sum":
            raise ModelInputError("a binary policy cannot add rewards up (a sum of 0/1 is not 0/1)")
        if len(self.reward_range) != 2:
            raise ModelInputError("reward_range must be [low, high] with low < high")
        low, high = (float(v) for v in self.reward_range)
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

    def _check_arm_features(self) -> None:
        if self.model not in get_args(Model):
            raise ModelInputError(f"model must be one of {', '.join(get_args(Model))}")
        rows = self.arm_features
        if self.model == "disjoint":
            if rows is not None:
                raise ModelInputError("arm_features are for model 'hybrid'")
            return
        if not rows or not rows[0]:
            raise ModelInputError("a hybrid policy needs arm_features: at least one number per arm")
        m = len(rows[0])
        if any(len(row) != m for row in rows):
            raise ModelInputError("every arm needs the same number of arm features")
        if m > MAX_ARM_FEATURES or m * len(rows) > MAX_ARM_FEATURE_NUMBERS:
            raise ModelInputError(
                f"at most {MAX_ARM_FEATURES} arm features per arm and "
                f"{MAX_ARM_FEATURE_NUMBERS} in all"
            )
        if not all(math.isfinite(v) and abs(v) <= MAX_MAGNITUDE for row in rows for v in row):
            raise ModelInputError(f"arm features must be finite, of magnitude <= {MAX_MAGNITUDE:g}")

    @property
    def n_arm_features(self) -> int:
        """``m``: each arm's number of features (0 for disjoint arms)."""
        return len(self.arm_features[0]) if self.model == "hybrid" and self.arm_features else 0

    def check_shape(self, n_arms: int, n_features: int) -> None:
        """The memory bounds of a policy with ``n_arms`` arms of ``n_features`` features."""
        self.check_draws(n_arms)
        if n_arms * n_features**2 > MAX_MATRIX_ENTRIES:
            raise ModelInputError(
                f"arms x n_features^2 must be at most {MAX_MATRIX_ENTRIES} (memory bound)"
            )
        m = self.n_arm_features
        if m and n_arms * n_features**2 * m > MAX_MATRIX_ENTRIES:
            raise ModelInputError(
                f"arms x n_features^2 x arm features must be at most {MAX_MATRIX_ENTRIES} "
                "(a hybrid model's memory bound)"
            )
        if m:
            self.model_config(n_arms, n_features)  # d m within the hybrid's bound
        if m and len(self.arm_features or ()) != n_arms:
            raise ModelInputError(f"arm_features must have one row per arm ({n_arms})")

    def check_draws(self, n_arms: int) -> None:
        """Thompson's memory bound: the draws of one decision over ``n_arms`` arms."""
        if self.exploration == "thompson" and n_arms * self.thompson_draws > MAX_THOMPSON_CELLS:
            raise ModelInputError(
                f"arms x thompson_draws must be at most {MAX_THOMPSON_CELLS} (the draws of "
                f"one decision are held in memory; here {n_arms} x {self.thompson_draws}): "
                "lower thompson_draws"
            )

    # -- the stored form ---------------------------------------------------------------------

    @classmethod
    def from_stored(cls, algorithm: str, stored: Mapping[str, Any]) -> PolicyConfig:
        """A stored policy's configuration, as it was stored: the keys it has (a null as the
        key missing: the algorithm's default), and no other key (one a newer version wrote is
        ignored). Every stored policy names its parameters (migrations 0005 and 0010 wrote in
        those it was stored before). Not checked against today's rules: a policy
        the rules of its day accepted keeps serving (its model still checks itself)."""
        given = {k: v for k, v in stored.items() if v is not None}
        config = object.__new__(cls)
        for f in dataclasses.fields(cls):
            value = algorithm if f.name == "algorithm" else given.get(f.name, f.default)
            object.__setattr__(config, f.name, value)
        config._resolve()
        return config

    def to_stored(self) -> dict[str, Any]:
        """The stored form (JSON): every parameter, and the lifecycle's state once set."""
        stored = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("algorithm", "arm_features") and f.name not in _STATE
        }
        stored["reward_range"] = list(self.reward_range)
        stored["features"] = None if self.features is None else [dict(f) for f in self.features]
        if self.arm_features is not None:
            stored["arm_features"] = [list(row) for row in self.arm_features]
        if self.archived is not None:
            stored["archived"] = self.archived
        if self.retired_arms is not None:
            stored["retired_arms"] = list(self.retired_arms)
        return stored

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
            "n_arm_features": self.n_arm_features,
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
        """A fresh model: ``CalLinUCB`` or ``LinUCB``, over disjoint arms or (``hybrid``) arms
        described by the first ``n_arms`` rows of ``arm_features``."""
        config = self.model_config(n_arms, n_features)
        calibrated = isinstance(config, CalLinUCBConfig)
        if self.model == "disjoint":
            return CalLinUCB(config) if calibrated else LinUCB(config)  # type: ignore[arg-type]
        features = (self.arm_features or ())[:n_arms]
        if calibrated:
            return HybridCalLinUCB(config, features)  # type: ignore[arg-type]
        return HybridLinUCB(config, features)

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
        low, high = (float(v) for v in self.reward_range)
        window, default = self.reward_window_seconds, self.default_reward
        return RewardRules(
            window=None if window is None else float(window),
            default=None if default is None else float(default),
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
