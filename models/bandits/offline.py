"""A candidate policy played along a logged stream: its action distribution at every round.

This is what off-policy evaluation (``models.ope``) weighs the log's rewards by, and how a
policy is warm-started from another policy's log. The candidate starts fresh (or from a given
model) and walks the log in order; at round ``i`` it gives ``pi(. | x_i)`` over the round's
eligible arms (``models.bandits.exploration.distribution``, Thompson's seeded by the round's
event id), then learns the *logged* action's reward, as Personalizer's offline evaluation does.

Why learning from another policy's actions is sound here: each arm's ridge regression is a
regression of that arm's reward on the context, and which rows an arm gets depends only on
the contexts (and the logging policy's own randomness), not on the rewards themselves, so a
well-specified regression stays unbiased whichever policy chose the rows. What changes is how
many rows each arm gets, hence its uncertainty: an arm the logging policy seldom played keeps
a wide bound. A CalLinUCB candidate calibrates on the forecasts it made for the logged arms
before learning them (its prequential points) and refits on its ``refit_every_n`` schedule,
exactly as the server does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.exploration import distribution, eligible_mask
from caldec.models.bandits.linucb import LinUCB
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.serving import ServedPolicy, ServingRules
from caldec.models.bandits.window import CalibrationWindow, refit_when_due
from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import BanditLog
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class LoggedStream:
    """Logged rounds in log order: contexts ``(n, d)`` shared or ``(n, K, d)`` per arm, the
    logged actions and rewards, the event ids (seeding Thompson's draws) and, optionally, each
    round's eligible arm indices."""

    contexts: FloatArray
    actions: np.ndarray
    rewards: FloatArray
    event_ids: Sequence[str]
    eligible: Sequence[Sequence[int] | None] | None = None

    def __post_init__(self) -> None:
        n = self.actions.shape[0]
        if self.contexts.shape[0] != n or self.rewards.shape[0] != n or len(self.event_ids) != n:
            raise ModelInputError("contexts, actions, rewards and event ids must have one row each")
        if self.eligible is not None and len(self.eligible) != n:
            raise ModelInputError("eligible must have one entry per round")
        if not np.all(np.isfinite(self.contexts)) or not np.all(np.isfinite(self.rewards)):
            raise ModelInputError("contexts and rewards must be finite")


def play_candidate(
    model: LinUCB,
    serving: ServingRules,
    stream: LoggedStream,
    progress: Callable[[int], None] | None = None,
) -> FloatArray:
    """The candidate's ``(n, K)`` action distribution along ``stream``; ``model`` learns the
    logged rewards as it goes (it is changed in place: pass a fresh one to evaluate)."""
    policy = ServedPolicy(model=model, serving=serving)
    k = model.config.n_arms
    n = stream.actions.shape[0]
    out = np.empty((n, k))
    window = CalibrationWindow() if isinstance(model, CalLinUCB) else None
    thompson = serving.exploration.kind == "thompson"
    for i in range(n):
        x = stream.contexts[i]
        arm = int(stream.actions[i])
        mask = None if stream.eligible is None else eligible_mask(k, stream.eligible[i])
        scores = model.score(x)
        rng = serving.explorer(stream.event_ids[i])() if thompson else None
        out[i] = distribution(model, x, serving.exploration, mask, rng=rng, scores=scores)
        reward = float(stream.rewards[i])
        row = x[arm] if x.ndim == 2 else x
        policy.learn(arm, row, reward)
        if progress is not None and (i + 1) % 1000 == 0:
            progress(i + 1)
        if window is None:
            continue
        fstd = scores.forecast_std[arm] if scores.forecast_std is not None else 1.0
        window.add(stream.event_ids[i], arm, row, reward, float(scores.mean[arm]), float(fstd))
        refit_when_due(policy, window)
    return out


def frozen_distribution(
    model: LinUCB, serving: ServingRules, contexts: ArrayLike, event_ids: Sequence[str]
) -> FloatArray:
    """A fixed model's ``(n, K)`` action distribution (it learns nothing along the way)."""
    x = np.asarray(contexts, dtype=np.float64)
    out = np.empty((x.shape[0], model.config.n_arms))
    thompson = serving.exploration.kind == "thompson"
    for i in range(x.shape[0]):
        rng = serving.explorer(event_ids[i])() if thompson else None
        out[i] = distribution(model, x[i], serving.exploration, rng=rng)
    return out


def candidate_distribution(
    config: PolicyConfig | None, log: BanditLog, progress: Callable[[int], None] | None = None
) -> np.ndarray:
    """A candidate's ``(n, K)`` action distribution along ``log``: a fresh policy of
    ``config`` played along it, or (``None``) every eligible arm equally likely."""
    k = log.n_actions
    if config is None:
        if log.eligible is None:
            return np.full((log.n, k), 1.0 / k)
        out = np.zeros((log.n, k))
        for i, arms in enumerate(log.eligible):
            idx = list(range(k)) if arms is None else arms
            out[i, idx] = 1.0 / len(idx)
        return out
    d = int(log.contexts.shape[-1])
    config.check_draws(k)
    stream = LoggedStream(log.contexts, log.actions, log.rewards, log.event_ids, log.eligible)
    return play_candidate(config.new_model(k, d), config.serving_rules(), stream, progress)
