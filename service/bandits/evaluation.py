"""Offline evaluation of candidate policy settings on logged feedback.

Each candidate (a policy configuration, validated like ``POST /policies``, or ``uniform``) is
played along the log (``models.bandits.offline.play_candidate``: its action distribution at each
round, learning the logged rewards as it goes), and its value is estimated by the direct method,
IPS, SNIPS and doubly robust (``models.ope.estimators``) with bootstrap intervals, effective
sample sizes and warnings. ``caldec ope`` runs it on a file or a policy's log;
``POST /policies/{name}/evaluations`` runs it in the background on the policy's own log.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, Literal, cast

import numpy as np
from pydantic import Field

from caldec.models.bandits.offline import candidate_distribution
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.errors import ModelInputError
from caldec.models.ope.estimators import BootstrapConfig, evaluate_candidate
from caldec.models.ope.logs import BanditLog
from caldec.models.ope.reward_model import cross_fitted_rewards
from caldec.service.bandits.schemas import ArmFeatures, PolicyParams
from caldec.service.core.schemas import FiniteFloat, Name, Strict, StrictInt

MAX_CANDIDATES = 20


class CandidateSpec(PolicyParams):
    """A candidate: a policy configuration (every ``POST /policies`` parameter), or
    ``uniform`` (every eligible arm equally likely). A ``hybrid`` candidate describes the
    log's arms by ``arm_features`` (on a hybrid policy's own log: the policy's, when left out)."""

    name: Name
    algorithm: Literal["linucb", "callinucb", "uniform"]
    model: Literal["disjoint", "hybrid"] = "disjoint"
    arm_features: dict[Name, ArmFeatures] | None = Field(default=None, max_length=1000)

    def config(self, algorithm: str, actions: list[str] | None = None) -> PolicyConfig:
        """The configuration; a hybrid one's arm features in the order of ``actions`` (the
        log's arms; ``None``: only the rules are checked, the log is not known yet)."""
        base = super().config(algorithm)
        if self.model == "disjoint":
            if self.arm_features is not None:
                raise ModelInputError("arm_features are for model 'hybrid'")
            return base
        if self.arm_features is None:
            if actions is None:
                return base
            raise ModelInputError(
                "a hybrid candidate needs arm_features (on a hybrid policy's log it takes the "
                "policy's own)"
            )
        if actions is None:
            rows = list(self.arm_features.values())
        else:
            missing = [a for a in actions if a not in self.arm_features]
            if missing:
                raise ModelInputError(
                    f"arm_features must describe every arm of the log (missing: "
                    f"{', '.join(missing[:3])})"
                )
            rows = [self.arm_features[a] for a in actions]
        described = tuple(tuple(row) for row in rows)
        return dataclasses.replace(base, model="hybrid", arm_features=described)

    def policy_config(self, actions: list[str] | None = None) -> PolicyConfig | None:
        """The candidate's configuration, with ``POST /policies``'s defaults (``None``:
        uniform), over the log's arms ``actions``."""
        return None if self.algorithm == "uniform" else self.config(self.algorithm, actions)

    def stored_params(self) -> dict[str, Any]:
        """Every parameter, defaults filled in, as a policy would store them (``uniform`` uses
        none: its parameters as given, with LinUCB's algorithm-dependent defaults)."""
        algorithm = "linucb" if self.algorithm == "uniform" else self.algorithm
        return self.config(algorithm).to_stored()


EstimatorName = Literal["dm", "ips", "snips", "dr"]


def _every_estimator() -> list[EstimatorName]:
    return ["dm", "ips", "snips", "dr"]


class EvaluationRequest(Strict):
    candidates: list[CandidateSpec] = Field(min_length=1, max_length=MAX_CANDIDATES)
    estimators: list[EstimatorName] = Field(default_factory=_every_estimator, min_length=1)
    bootstrap_resamples: StrictInt = Field(default=500, ge=10, le=10_000)
    level: FiniteFloat = Field(default=0.95, ge=0.5, lt=1.0)
    seed: StrictInt = Field(default=0, ge=0, le=2**31 - 1)
    reward_model_folds: StrictInt = Field(default=2, ge=2, le=10)


def evaluate_log(
    log: BanditLog,
    request: EvaluationRequest,
    progress: Callable[[str, int], None] | None = None,
    check: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Every candidate's estimates on ``log`` (rounds without a propensity are left out, with
    a note; a log with none is refused). ``check`` is called between phases and every 1,000
    rounds a candidate plays: what it raises stops the evaluation (a cancel, a time limit)."""
    stop = check or (lambda: None)
    start = time.perf_counter()
    usable = log.usable()
    feedback = usable.feedback()
    rng = np.random.default_rng(request.seed)
    q = cross_fitted_rewards(
        usable.contexts,
        usable.actions,
        usable.rewards,
        usable.n_actions,
        n_folds=request.reward_model_folds,
        rng=rng,
    )
    stop()
    bootstrap = BootstrapConfig(
        n_resamples=request.bootstrap_resamples, level=request.level, seed=request.seed
    )
    results = []
    for spec in request.candidates:
        stop()
        played = _played(spec, usable, progress, check)
        stop()
        estimates = evaluate_candidate(feedback, played, q, tuple(request.estimators), bootstrap)
        results.append(
            {
                "name": spec.name,
                "algorithm": spec.algorithm,
                "params": spec.stored_params(),
                **estimates,
            }
        )
    return cast(
        dict[str, Any],
        finite_json(
            {
                "n_rounds": usable.n,
                "n_actions": usable.n_actions,
                "logged_value": float(usable.rewards.mean()),
                "min_pscore": float(usable.pscores.min()),
                "notes": list(usable.notes),
                "candidates": results,
                "seconds": round(time.perf_counter() - start, 3),
            }
        ),
    )


def _played(
    spec: CandidateSpec,
    usable: BanditLog,
    progress: Callable[[str, int], None] | None,
    check: Callable[[], None] | None,
) -> np.ndarray:
    """The candidate's action distribution along the log, reporting every 1,000 rounds."""

    def step(i: int) -> None:
        if progress is not None:
            progress(spec.name, i)
        if check is not None:
            check()

    watched = None if progress is None and check is None else step
    actions = usable.action_names or [str(i) for i in range(usable.n_actions)]
    try:
        return candidate_distribution(spec.policy_config(list(actions)), usable, watched)
    except ModelInputError as exc:
        raise ModelInputError(f"candidate {spec.name!r}: {exc}") from exc


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float as ``None`` (JSON has no NaN; an estimate whose
    weights are all 0 has no value)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value
