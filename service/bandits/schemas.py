"""HTTP schemas of the bandit domain. Validation happens here, once, at the boundary."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, model_validator

from caldec.models.bandits.policy import (
    BOUNDS,
    MAX_ARM_FEATURES,
    MAX_REWARD,
    MultipleRewards,
    PolicyConfig,
)
from caldec.models.bandits.serving import Calibration, RefitMode
from caldec.service.core.schemas import (
    EventId,
    FiniteFloat,
    Name,
    Strict,
    StrictBool,
    StrictInt,
    UtcDatetime,
)

Reward = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_REWARD, le=MAX_REWARD)]
ArmName = Name  # arms are names too (they reach the database and the logs)
_D = PolicyConfig()  # every default of a policy's parameters is PolicyConfig's
_UNSET = object()


def _param(name: str, default: Any = _UNSET) -> Any:
    """A parameter's field: its default (PolicyConfig's unless given) and its bounds
    (``models.bandits.policy.BOUNDS``, which PolicyConfig checks as well)."""
    value = getattr(_D, name) if default is _UNSET else default
    return Field(default=value, **BOUNDS[name])


# a category's text: no NUL or control characters (they reach the stored parameters)
CategoryText = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]+$")]
# a named context's value: a number, a category (string) or null (no category)
FeatureValue = StrictInt | FiniteFloat | CategoryText | None  # int first: 12345 stays an int


class FeatureSpec(Strict):
    """One declared feature (models/bandits/features.py): ``numeric`` (one column, required),
    ``categorical`` (one-hot over ``vocabulary``) or ``hashed`` (one-hot over ``buckets``)."""

    name: Name
    type: Literal["numeric", "categorical", "hashed"]
    vocabulary: list[CategoryText] | None = Field(default=None, min_length=1, max_length=10_000)
    buckets: StrictInt | None = Field(default=None, ge=1, le=100_000)

    @model_validator(mode="after")
    def _shape(self) -> FeatureSpec:
        if self.type == "categorical" and self.vocabulary is None:
            raise ValueError(f"categorical feature {self.name!r} needs a vocabulary")
        if self.type == "categorical" and len(set(self.vocabulary or ())) != len(
            self.vocabulary or ()
        ):
            raise ValueError(f"the vocabulary of {self.name!r} repeats a value")
        if self.type == "hashed" and self.buckets is None:
            raise ValueError(f"hashed feature {self.name!r} needs buckets")
        if self.type != "categorical" and self.vocabulary is not None:
            raise ValueError(f"only a categorical feature has a vocabulary ({self.name!r})")
        if self.type != "hashed" and self.buckets is not None:
            raise ValueError(f"only a hashed feature has buckets ({self.name!r})")
        return self

    @property
    def width(self) -> int:
        if self.type == "numeric":
            return 1
        return len(self.vocabulary or ()) if self.type == "categorical" else int(self.buckets or 0)


class PolicyParams(Strict):
    """Parameters of a policy; omitted ones take the documented defaults."""

    alpha: FiniteFloat = _param("alpha")
    ridge: FiniteFloat = _param("ridge")
    # scale the bound by each arm's residual noise estimate (default: CalLinUCB yes, LinUCB no)
    estimate_noise: StrictBool | None = None
    refactor_every: StrictInt = _param("refactor_every")
    # Input bounds, checked before anything is written: every context value must satisfy
    # |x| <= feature_bound, every reward must lie in reward_range (422 otherwise).
    feature_bound: FiniteFloat = _param("feature_bound")
    reward_range: tuple[Reward, Reward] = _D.reward_range
    # prequential: every reward trains the policy and is a calibration point, judged by the
    # forecast logged with its decision. holdout (Algorithm 1): each refit takes a fresh random
    # calibration_fraction of the window back out of a copy of the regression and calibrates on
    # its forecasts; the serving regression still learns from every reward.
    calibration: Calibration = _D.calibration
    calibration_fraction: FiniteFloat | None = _param("calibration_fraction", None)
    recalibrator: Literal["isotonic", "sigmoid", "sigmoid-logit"] = _D.recalibrator
    # continuous: Gaussian predictive forecast, quantile recalibration. binary: Bernoulli
    # forecast, Platt or isotonic calibration. auto: binary after the first 50 rewards if all
    # were 0 or 1 (LinUCB until then), continuous from the first other value on.
    reward_type: Literal["auto", "continuous", "binary"] = _D.reward_type
    binary_recalibrator: Literal["platt", "isotonic"] = _D.binary_recalibrator
    # how CalLinUCB's score is made from the recalibrated forecast (models/bandits/callinucb.py)
    score: Literal["scaled", "quantile", "mean"] = _D.score
    per_arm: StrictBool = _D.per_arm
    min_calibration_points: StrictInt = _param("min_calibration_points")
    quantile_clip: FiniteFloat = _param("quantile_clip")
    refit_every_n: StrictInt = _param("refit_every_n")
    refit_every_seconds: FiniteFloat = _param("refit_every_seconds")
    # background: the server's worker refits (after N rewards or T seconds). inline: the reward
    # request that brings the N-th new calibration reward refits before it answers, so a
    # sequential replay is deterministic (no T trigger).
    refit_mode: RefitMode = _D.refit_mode
    calibration_eval_fraction: FiniteFloat = _param("calibration_eval_fraction")
    # [ours] the newest rewards a refit calibrates on: recent enough that their forecasts come
    # from a model like the serving one (older prequential forecasts are stale)
    calibration_window: StrictInt = _param("calibration_window")
    seed: StrictInt = _param("seed")
    # Reward semantics (README, "Reward windows"). No window: every reward is learned whenever
    # it arrives. With a window, an event's reward counts only if it arrives within this many
    # seconds of the decision; later ones are logged, not learned.
    reward_window_seconds: FiniteFloat | None = _param("reward_window_seconds", None)
    # learned for an event with no reward when its window closes (None: nothing is learned)
    default_reward: Reward | None = None
    # several rewards for one event: the earliest counts, or (with a window) their sum
    multiple_rewards: MultipleRewards = _D.multiple_rewards
    # How a decision is drawn from the scores (models/bandits/exploration.py); every decision
    # logs and returns the probability of its arm. ucb: the top bound (ties shared). epsilon:
    # a uniformly random eligible arm with probability epsilon. softmax: exp(ucb / temperature).
    # thompson: the top draw from each arm's (recalibrated) posterior, its probability a
    # Monte-Carlo estimate over thompson_draws draws seeded by the event.
    exploration: Literal["ucb", "epsilon", "softmax", "thompson"] = _D.exploration
    epsilon: FiniteFloat = _param("epsilon")
    temperature: FiniteFloat = _param("temperature")
    thompson_draws: StrictInt = _param("thompson_draws")
    # named features: contexts may then be JSON objects {feature: value}, encoded in this order
    # into n_features columns (which must equal the schema's width)
    features: list[FeatureSpec] | None = Field(default=None, min_length=1, max_length=1000)

    def config(self, algorithm: str) -> PolicyConfig:
        """These parameters as the policy's configuration, its algorithm's defaults filled in
        (``ModelInputError`` where they break a rule: the reward rules, the model's bounds)."""
        given = self.model_dump(exclude=_NOT_PARAMETERS)
        return PolicyConfig(algorithm=algorithm, **given)  # type: ignore[arg-type]

    @model_validator(mode="after")
    def _rules(self) -> PolicyParams:
        self.config("linucb")  # the rules that do not depend on the algorithm
        return self


_NOT_PARAMETERS = {"name", "algorithm", "arms", "n_features", "model", "arm_features"}
ArmFeatures = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_ARM_FEATURES)]


class PolicyCreate(PolicyParams):
    name: Name
    algorithm: Literal["linucb", "callinucb"]
    arms: list[ArmName] = Field(min_length=1, max_length=1000)
    n_features: StrictInt = Field(ge=1, le=2000)
    # disjoint: one regression per arm. hybrid: arms described by arm_features (every arm's,
    # the same count each), with a shared part over the context crossed with them (Li et al.
    # 2010), so a new arm is scored from its features before its first reward
    model: Literal["disjoint", "hybrid"] = "disjoint"
    arm_features: dict[ArmName, ArmFeatures] | None = Field(default=None, max_length=1000)

    def config(self, algorithm: str) -> PolicyConfig:
        rows = None
        if self.arm_features is not None:
            rows = [self.arm_features[arm] for arm in self.arms if arm in self.arm_features]
        given = self.model_dump(exclude=_NOT_PARAMETERS)
        return PolicyConfig(
            algorithm=algorithm,  # type: ignore[arg-type]
            model=self.model,
            arm_features=rows,  # type: ignore[arg-type]
            **given,
        )

    @model_validator(mode="after")
    def _check(self) -> PolicyCreate:
        if len(set(self.arms)) != len(self.arms):
            raise ValueError("arms must be unique")
        if self.arm_features is not None and set(self.arm_features) != set(self.arms):
            missing = sorted(set(self.arms) - set(self.arm_features))[:3]
            extra = sorted(set(self.arm_features) - set(self.arms))[:3]
            raise ValueError(
                "arm_features must describe every arm and no other"
                + (f" (missing: {', '.join(missing)})" if missing else "")
                + (f" (not an arm: {', '.join(extra)})" if extra else "")
            )
        if self.features is not None:
            names = [f.name for f in self.features]
            if len(set(names)) != len(names):
                raise ValueError("feature names must be unique")
            width = sum(f.width for f in self.features)
            if width != self.n_features:
                raise ValueError(
                    f"the features encode to {width} columns, so n_features must be {width}"
                )
        self.config(self.algorithm).check_shape(len(self.arms), self.n_features)
        return self


class ArmScore(BaseModel):
    arm: str
    mean: float  # the regression's mean reward
    std: float  # posterior standard deviation of the mean
    ucb: float  # the score the policy maximises
    # the probability that the policy chose this arm (0 for the decision's other arms under
    # ucb without a tie; thompson: the Monte-Carlo share)
    probability: float | None = None
    # CalLinUCB only: the recalibrated expected reward, and the standard deviation of the
    # predictive forecast of one reward (logged as the prequential calibration point)
    expected: float | None = None
    forecast_std: float | None = None


class ChooseArmRequest(Strict):
    policy: Name
    # a vector, or (a policy with named features) an object {feature: value}
    context: list[FiniteFloat] | dict[Name, FeatureValue] | None = Field(
        default=None, max_length=2000
    )
    contexts: dict[ArmName, list[FiniteFloat] | dict[Name, FeatureValue]] | None = Field(
        default=None, max_length=1000
    )
    event_id: EventId | None = None
    # the arms this request may choose from (all by default), or the ones it may not;
    # per-arm contexts are then needed for the eligible arms only
    arms: list[ArmName] | None = Field(default=None, min_length=1, max_length=1000)
    excluded_arms: list[ArmName] | None = Field(default=None, max_length=1000)

    @model_validator(mode="after")
    def _one_of(self) -> ChooseArmRequest:
        if (self.context is None) == (self.contexts is None):
            raise ValueError("give exactly one of 'context' (shared) or 'contexts' (per arm)")
        if self.arms is not None and self.excluded_arms is not None:
            raise ValueError("give at most one of 'arms' (eligible) or 'excluded_arms'")
        return self


class ChooseArmResponse(BaseModel):
    event_id: str
    arm: str
    # the probability with which the policy chose this arm (exact, or thompson's Monte-Carlo
    # estimate): the propensity that off-policy evaluation divides by
    probability: float
    model_version: int
    scores: list[ArmScore]


class ArmCreate(Strict):
    arm: ArmName
    # a hybrid policy's new arm: its features (the count every arm has); a retired arm
    # brought back with features is described anew. A disjoint policy takes none.
    features: ArmFeatures | None = None


class ArmDescribe(Strict):
    features: ArmFeatures


class RewardEvent(Strict):
    event_id: EventId
    reward: Reward
    # tells several rewards of one event apart (sum policies); a retry repeats it
    reward_id: EventId | None = None
    # event ids are unique per policy: name it when the id may be used by several of the
    # policies the key can use (else it is resolved among them; ambiguous is a 409)
    policy: Name | None = None


class RewardRequest(Strict):
    event_id: EventId | None = None
    reward: Reward | None = None
    reward_id: EventId | None = None
    # the policy of the event (or, with ``events``, of every event that names none)
    policy: Name | None = None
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
            if self.policy is None:
                return self.events
            return [
                e if e.policy is not None else e.model_copy(update={"policy": self.policy})
                for e in self.events
            ]
        if self.event_id is None or self.reward is None:  # pragma: no cover - see _one_of
            raise ValueError("'event_id' and 'reward' are both required")
        # a single event: the request's own fields of one
        return [RewardEvent.model_validate(self.model_dump(include=set(RewardEvent.model_fields)))]


RewardStatus = Literal["recorded", "pending", "late", "duplicate"]
UsedFor = Literal["training", "calibration", "both"]


class RewardResult(BaseModel):
    event_id: str
    policy: str | None = None  # the policy whose event this was
    # recorded: what the learner learns for this event. pending: kept to be added up when the
    # window closes (sum). late: after the window closed, logged but not learned.
    # duplicate: this reward was already logged (a retry).
    status: RewardStatus
    used_for: UsedFor | None  # null for a late reward (logged, not learned)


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
    quarantined_rewards: int = 0  # logged but not learnable (flagged, skipped by every replay)


class PolicyOut(BaseModel):
    name: str
    algorithm: str
    arms: list[str]
    n_features: int
    params: dict[str, Any]
    model_version: int
    recalibrated: bool
    # unavailable: its stored state could not be loaded (requests get 503; the others serve)
    status: Literal["serving", "unavailable", "archived"] = "serving"
    unavailable_reason: str | None = None
    counts: PolicyCounts
    calibration: dict[str, Any] | None
    created_at: UtcDatetime
    last_decision_at: UtcDatetime | None = None  # the newest logged decision (None: none yet)


class ModelVersionOut(BaseModel):
    version: int
    reason: str
    log_position: int
    n_calibration: int
    metrics: dict[str, Any]
    created_at: UtcDatetime


class RefitOut(BaseModel):
    policy: str
    accepted: bool
    model_version: int  # serving after the refit: the version it stored, or the one kept
    detail: str  # what the refit did, in words
    metrics: dict[str, Any]


class RefitAttemptOut(BaseModel):
    """A stored refit attempt; ``calibration_error_before`` is the serving recalibrator's
    held-out error, ``calibration_error_candidate`` the candidate's (lower is better)."""

    id: int
    accepted: bool
    model_version: int
    log_position: int
    n_calibration: int
    calibration_error_before: float | None
    calibration_error_candidate: float | None
    metrics: dict[str, Any]
    created_at: UtcDatetime
