"""HTTP schemas of the bandit domain. Validation happens here, once, at the boundary."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Name = Annotated[str, Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.:-]+$")]
ArmName = Annotated[str, Field(min_length=1, max_length=100)]
EventId = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$")]

MAX_MATRIX_ENTRIES = 4_000_000  # K * d * d: 32 MB of float64 per matrix stack


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PolicyParams(Strict):
    """Parameters of a policy; omitted ones take the documented defaults."""

    alpha: FiniteFloat = Field(default=1.0, ge=0.0, le=100.0)
    ridge: FiniteFloat = Field(default=1.0, gt=0.0, le=1e6)
    estimate_noise: bool = False
    refactor_every: int = Field(default=256, ge=1, le=100_000)
    calibration: Literal["holdout", "prequential"] = "holdout"
    calibration_fraction: FiniteFloat | None = Field(default=None, ge=0.0, le=0.9)
    recalibrator: Literal["isotonic", "sigmoid"] = "isotonic"
    per_arm: bool = False
    min_calibration_points: int = Field(default=30, ge=2, le=1_000_000)
    quantile_clip: FiniteFloat = Field(default=1e-4, gt=0.0, lt=0.5)
    refit_every_n: int = Field(default=50, ge=1, le=10_000_000)
    refit_every_seconds: FiniteFloat = Field(default=300.0, gt=0.0)
    # background: the server's worker refits (after N rewards or T seconds). inline: the reward
    # request that brings the N-th new calibration reward refits before it answers, so a
    # sequential replay is deterministic (no T trigger).
    refit_mode: Literal["background", "inline"] = "background"
    calibration_eval_fraction: FiniteFloat = Field(default=0.25, gt=0.0, lt=1.0)
    calibration_window: int = Field(default=10_000, ge=10, le=1_000_000)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    # Reward semantics (README, "Reward windows"). No window: every reward is learned whenever
    # it arrives. With a window, an event's reward counts only if it arrives within this many
    # seconds of the decision; later ones are logged, not learned.
    reward_window_seconds: FiniteFloat | None = Field(default=None, gt=0.0, le=30 * 86400.0)
    # learned for an event with no reward when its window closes (None: nothing is learned)
    default_reward: FiniteFloat | None = None
    # several rewards for one event: the earliest counts, or (with a window) their sum
    multiple_rewards: Literal["earliest", "sum"] = "earliest"

    @model_validator(mode="after")
    def _reward_rules(self) -> PolicyParams:
        if self.reward_window_seconds is None and self.default_reward is not None:
            raise ValueError("default_reward needs reward_window_seconds (when would it apply?)")
        if self.reward_window_seconds is None and self.multiple_rewards == "sum":
            raise ValueError("multiple_rewards='sum' needs reward_window_seconds (when to add up)")
        return self


class PolicyCreate(PolicyParams):
    name: Name
    algorithm: Literal["linucb", "callinucb"]
    arms: list[ArmName] = Field(min_length=1, max_length=1000)
    n_features: int = Field(ge=1, le=2000)

    @model_validator(mode="after")
    def _check(self) -> PolicyCreate:
        if len(set(self.arms)) != len(self.arms):
            raise ValueError("arms must be unique")
        if len(self.arms) * self.n_features**2 > MAX_MATRIX_ENTRIES:
            raise ValueError(
                f"len(arms) * n_features^2 must be at most {MAX_MATRIX_ENTRIES} (memory bound)"
            )
        return self

    def resolved_params(self) -> dict[str, Any]:
        """All parameters with defaults filled in: what is stored and served.

        [ours] LinUCB trains on every reward unless asked otherwise (fraction 0); CalLinUCB holds
        out 20% of events for its recalibrator, as Algorithm 1's D_cal.
        """
        params = self.model_dump(exclude={"name", "algorithm", "arms", "n_features"})
        if params["calibration_fraction"] is None:
            params["calibration_fraction"] = 0.2 if self.algorithm == "callinucb" else 0.0
        if params["calibration"] == "prequential":
            params["calibration_fraction"] = 0.0
        return params


class ArmScore(BaseModel):
    arm: str
    mean: float
    std: float
    ucb: float


class ChooseArmRequest(Strict):
    policy: Name
    context: list[FiniteFloat] | None = Field(default=None, max_length=2000)
    contexts: dict[ArmName, list[FiniteFloat]] | None = Field(default=None, max_length=1000)
    event_id: EventId | None = None

    @model_validator(mode="after")
    def _one_of(self) -> ChooseArmRequest:
        if (self.context is None) == (self.contexts is None):
            raise ValueError("give exactly one of 'context' (shared) or 'contexts' (per arm)")
        return self


class ChooseArmResponse(BaseModel):
    event_id: str
    arm: str
    model_version: int
    scores: list[ArmScore]


class RewardEvent(Strict):
    event_id: EventId
    reward: FiniteFloat
    # tells several rewards of one event apart (sum policies); a retry repeats it
    reward_id: EventId | None = None


class RewardRequest(Strict):
    event_id: EventId | None = None
    reward: FiniteFloat | None = None
    reward_id: EventId | None = None
    events: list[RewardEvent] | None = Field(default=None, min_length=1)

    @model_validator(mode="after")
    def _one_of(self) -> RewardRequest:
        single = self.event_id is not None or self.reward is not None or self.reward_id is not None
        if single == (self.events is not None):
            raise ValueError("give either 'event_id' and 'reward', or 'events'")
        if single and (self.event_id is None or self.reward is None):
            raise ValueError("'event_id' and 'reward' are both required")
        return self

    def items(self) -> list[RewardEvent]:
        if self.events is not None:
            return self.events
        if self.event_id is None or self.reward is None:  # pragma: no cover - see _one_of
            raise ValueError("'event_id' and 'reward' are both required")
        return [RewardEvent(event_id=self.event_id, reward=self.reward, reward_id=self.reward_id)]


class RewardResult(BaseModel):
    event_id: str
    # recorded: what the learner learns for this event. pending: kept to be added up when the
    # window closes (sum). late: after the window closed, logged but not learned.
    # duplicate: this reward was already logged (a retry).
    status: Literal["recorded", "pending", "late", "duplicate"]
    used_for: Literal["training", "calibration", "both"]


class RewardResponse(BaseModel):
    accepted: int  # newly logged (recorded, pending or late)
    duplicates: int
    late: int = 0
    results: list[RewardResult]


class PolicyCounts(BaseModel):
    decisions: int
    rewards: int
    calibration_rewards: int
    training_rewards: int


class PolicyOut(BaseModel):
    name: str
    algorithm: str
    arms: list[str]
    n_features: int
    params: dict[str, Any]
    model_version: int
    recalibrated: bool
    counts: PolicyCounts
    calibration: dict[str, Any] | None
    created_at: datetime


class ModelVersionOut(BaseModel):
    version: int
    reason: str
    log_position: int
    n_calibration: int
    metrics: dict[str, Any]
    created_at: datetime


class RefitOut(BaseModel):
    policy: str
    accepted: bool
    model_version: int
    metrics: dict[str, Any]
