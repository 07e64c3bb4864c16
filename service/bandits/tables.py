"""Tables of the bandit domain: policies, decisions, rewards and model versions."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from caldec.models.bandits.policy import PolicyConfig
from caldec.service.core.db import Base, BigIntKey, utcnow

# The partial index's condition, as each dialect spells it; queries use the same text so that
# the planner can prove the index applies.
UNSETTLED = {"postgresql": "settled = false", "sqlite": "settled = 0"}


class PolicyRow(Base):
    __tablename__ = "policies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    algorithm: Mapped[str] = mapped_column(String(20))
    arms: Mapped[list[str]] = mapped_column(JSON)
    n_features: Mapped[int] = mapped_column(Integer)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)  # PolicyConfig.to_stored()
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    @property
    def config(self) -> PolicyConfig:
        """The stored parameters, read the one way (``PolicyConfig.from_stored``)."""
        return PolicyConfig.from_stored(self.algorithm, self.params)


class DecisionRow(Base):
    """One ``/choose-arm`` answer, written before the answer is sent."""

    __tablename__ = "decisions"

    id: Mapped[int] = mapped_column(BigIntKey, primary_key=True, autoincrement=True)
    # unique per policy (migration 0009): two policies' events never share a namespace
    event_id: Mapped[str] = mapped_column(String(128))
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    context: Mapped[Any] = mapped_column(JSON)  # list (shared) or {arm: list}
    arm: Mapped[str] = mapped_column(String(100))
    arm_index: Mapped[int] = mapped_column(Integer)
    scores: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    model_version: Mapped[int] = mapped_column(Integer)
    is_calibration: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # NULL: the policy has no reward window. False: the window is open or not yet settled.
    # True: settled (the default or summed reward, if any, is in ``rewards``).
    settled: Mapped[bool | None] = mapped_column(Boolean, nullable=True, default=None)
    # the probability with which the policy chose ``arm`` (its propensity; NULL: logged before
    # migration 0008, unknown), and the arms it could choose from (NULL: every arm)
    probability: Mapped[float | None] = mapped_column(Float, nullable=True, default=None)
    eligible: Mapped[list[str] | None] = mapped_column(JSON, nullable=True, default=None)
    # every scored arm's probability, in the order of ``scores`` (the eligible arms, or all
    # the policy's arms at the time): what export and off-policy evaluation read
    probabilities: Mapped[list[float] | None] = mapped_column(JSON, nullable=True, default=None)
    # the SHA-256 of the request as sent (its context, arms and excluded arms): a retry with
    # the same event id and fingerprint gets this decision back whatever changed since
    # (NULL: logged before migration 0009, compared by context and eligible arms instead)
    request_sha: Mapped[str | None] = mapped_column(String(64), nullable=True, default=None)

    __table_args__ = (
        # event_id first: the one index also serves look-ups by the id alone (across policies)
        UniqueConstraint("event_id", "policy_id", name="uq_decisions_event_policy"),
        Index(
            "ix_decisions_unsettled",
            "policy_id",
            "created_at",
            postgresql_where=text(UNSETTLED["postgresql"]),
            sqlite_where=text(UNSETTLED["sqlite"]),
        ),
    )


class RewardRow(Base):
    """What the learner learned for one event; its ``id`` is the log position that model
    versions refer to (``quarantined``: logged, but the model could not learn it). ``source``:
    webhook (the earliest reward), default (none arrived within the window), sum (the rewards
    that arrived within the window, added up)."""

    __tablename__ = "rewards"

    id: Mapped[int] = mapped_column(BigIntKey, primary_key=True, autoincrement=True)
    decision_id: Mapped[int] = mapped_column(ForeignKey("decisions.id"), unique=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    reward: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    source: Mapped[str] = mapped_column(String(10), default="webhook", server_default="webhook")
    # why the model could not learn this logged reward (replay and the learner skip it), or NULL
    quarantined: Mapped[str | None] = mapped_column(String(300), nullable=True, default=None)


class RewardMessageRow(Base):
    """A reward that arrived but is not (yet) what the learner learned: ``part`` (sum mode,
    waiting for the window to close) or ``late`` (after the window closed: logged, not
    learned). Unique per event and ``reward_key`` (the webhook's ``reward_id``, or empty)."""

    __tablename__ = "reward_messages"
    __table_args__ = (UniqueConstraint("decision_id", "reward_key"),)

    id: Mapped[int] = mapped_column(BigIntKey, primary_key=True, autoincrement=True)
    decision_id: Mapped[int] = mapped_column(ForeignKey("decisions.id"), index=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    reward_key: Mapped[str] = mapped_column(String(128))
    reward: Mapped[float] = mapped_column(Float)
    kind: Mapped[str] = mapped_column(String(10))  # part | late
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ModelVersionRow(Base):
    """A stored model: regression state and recalibrator as npz blobs, and where in the log
    (``log_position``, a ``rewards.id``) the state was taken."""

    __tablename__ = "model_versions"
    __table_args__ = (UniqueConstraint("policy_id", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    reason: Mapped[str] = mapped_column(String(20))  # initial | refit | snapshot | publish
    state: Mapped[bytes] = mapped_column(LargeBinary)
    recalibrator: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    log_position: Mapped[int] = mapped_column(BigIntKey, default=0)
    n_calibration: Mapped[int] = mapped_column(Integer, default=0)
    refit_mark: Mapped[int] = mapped_column(Integer, default=0)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # the version (same policy) whose blobs this one serves, when the model state did not
    # change (an archive, an unarchive, a rollback): ``state`` is then empty here
    blob_version: Mapped[int | None] = mapped_column(Integer, nullable=True, default=None)


class RefitAttemptRow(Base):
    """One refit that fit a candidate recalibrator, accepted or not: the version serving after
    it (the one it stored, or the one kept), where in the log it read, and its metrics (the
    held-out calibration error before and after, the reliability curves)."""

    __tablename__ = "refit_attempts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    accepted: Mapped[bool] = mapped_column(Boolean)
    model_version: Mapped[int] = mapped_column(Integer)
    log_position: Mapped[int] = mapped_column(BigIntKey, default=0)
    n_calibration: Mapped[int] = mapped_column(Integer, default=0)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class EvaluationRow(Base):
    """An offline evaluation of candidate settings on a policy's log (``POST
    /policies/{name}/evaluations``): queued, running, done or failed, with its result."""

    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    status: Mapped[str] = mapped_column(String(10))  # queued | running | done | failed
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True, default=None)
    error: Mapped[str | None] = mapped_column(String(1000), nullable=True, default=None)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(
        DateTime(timezone=True), nullable=True, default=None
    )
    # who runs it (a token per claim: a beat or result from an earlier claim changes nothing)
    claim: Mapped[str | None] = mapped_column(String(36), nullable=True, default=None)
    # a running job's last sign of life: one that stops beating is run again
    heartbeat_at: Mapped[datetime | None] = mapped_column(
        DateTime(timezone=True), nullable=True, default=None
    )
