"""caldec's own policies in process, exactly as the server runs them.

The loop drives the same ``models.bandits.serving.ServedPolicy`` as the server's runtime, built
from the same configuration (``models.bandits.policy.PolicyConfig``): its tie-breaks, what each
reward trains and calibrates, the calibration log of a refit and its acceptance are the
server's by construction. What this module keeps is the window of logged calibration points
(the server's decision log) and the refit trigger: exactly at every ``refit_every_n``-th
calibration reward, as the server's ``refit_mode="inline"`` (every bench policy's mode; in
process no time passes for the background mode's ``refit_every_seconds``). A sequential HTTP
replay of the same stream with the same event ids therefore makes the same decisions.

Event ids are ``{prefix}:{round}``. The benchmark's prefix is the dataset and seed, not the
policy, so every policy of a seed sees the same event ids, splits and tie-breaks: differences
between policies are paired per decision.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from caldec.experiments.bandits.policies import PolicySpec
from caldec.experiments.bandits.trace import Trace, event_id
from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.refit import RefitOutcome
from caldec.models.bandits.serving import ServedPolicy
from caldec.models.bandits.window import CalibrationWindow, refit_when_due
from caldec.models.calibration.metrics import bernoulli_pit, gaussian_pit
from caldec.models.datasets.bandit_tasks import BanditTask


def policy_config(spec: PolicySpec, seed: int) -> PolicyConfig:
    """The configuration ``POST /policies`` makes of the spec's parameters (the same
    defaults and checks: ``PolicyConfig``)."""
    return PolicyConfig(**{"seed": seed, **spec.params})  # as caldec_policy_body: the spec wins


def run_caldec(
    task: BanditTask,
    spec: PolicySpec,
    seed: int,
    name: str,
    record_scores: bool = False,
    event_prefix: str | None = None,
) -> Trace:
    """Play ``task`` with ``spec``; event ids are ``{event_prefix or name}:{t}``."""
    config = policy_config(spec, seed)
    config.check_shape(len(task.arms), task.n_features)
    policy = ServedPolicy(
        model=config.new_model(len(task.arms), task.n_features), serving=config.serving_rules()
    )
    prefix = event_prefix or name
    n, k = task.n_rounds, len(task.arms)
    chosen = np.empty(n, dtype=np.int64)
    chosen_mean, chosen_fstd = np.empty(n), np.empty(n)
    swaps: list[tuple[int, RefitOutcome]] = []  # (rounds played, the refit swapped in then)
    recorded = {key: np.empty((n, k)) for key in ("mean", "expected", "std", "z")}
    window = CalibrationWindow()
    start = time.perf_counter()
    for t in range(n):
        x = task.contexts[t]
        event = event_id(prefix, t)
        arm, s = policy.decide(x, event)
        reward = float(task.rewards[t, arm])
        chosen[t] = arm
        chosen_mean[t] = s.mean[arm]
        chosen_fstd[t] = s.forecast_std[arm] if s.forecast_std is not None else 1.0
        if record_scores:
            _record(recorded, t, s, policy.model.config.alpha)
        policy.learn(arm, x, reward)
        if not policy.recalibrates:
            continue
        window.add(event, arm, x, reward, s.mean[arm], chosen_fstd[t])
        outcome = refit_when_due(policy, window)
        if outcome is not None:
            swaps.append((t + 1, outcome))
    trace = Trace(chosen=chosen, seconds=time.perf_counter() - start, n_refits=len(swaps))
    model = policy.model
    if isinstance(model, CalLinUCB):
        kind = model.reward_type()
        trace.reward_type = kind
        rewards = task.rewards[np.arange(n), chosen]
        trace.pit_raw, trace.pit_recal = _pits(
            model, kind, chosen, chosen_mean, chosen_fstd, rewards, swaps, seed
        )
        trace.z_trace = [(t, [float(z) for z in o.metrics["exploration_z"]]) for t, o in swaps]
    if record_scores:
        trace.scores_mean = recorded["mean"]
        trace.scores_expected = recorded["expected"]
        trace.scores_std = recorded["std"]
        trace.scores_z = recorded["z"]
    return trace


def _record(recorded: dict[str, Any], t: int, s: Any, alpha: float) -> None:
    expected = s.expected if s.expected is not None else s.mean
    recorded["mean"][t] = s.mean
    recorded["expected"][t] = expected
    recorded["std"][t] = s.std
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (s.ucb - expected) / s.std
    recorded["z"][t] = np.where(s.std > 0, z, alpha)


def _pits(
    model: CalLinUCB,
    kind: str | None,
    arms: np.ndarray[Any, Any],
    mean: np.ndarray[Any, Any],
    fstd: np.ndarray[Any, Any],
    rewards: np.ndarray[Any, Any],
    swaps: list[tuple[int, RefitOutcome]],
    seed: int,
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Prequential PIT values of every reward under the forecast that chose its arm, raw and
    through the recalibrator in force at that round (the identity before the first). 0/1
    rewards get randomised PIT values of the Bernoulli forecast (one seeded draw per round,
    the same for raw and recalibrated)."""
    helper = CalLinUCB(model.config)
    helper.n_nonbinary_ = model.n_nonbinary_
    binary = kind == "binary"
    raw = np.clip(mean, 0.0, 1.0) if binary else gaussian_pit(mean, fstd, rewards)
    apply = helper.calibrated_probability if binary else helper.recalibrated_pit
    recal = raw.copy()
    for i, (first, outcome) in enumerate(swaps):
        last = swaps[i + 1][0] if i + 1 < len(swaps) else arms.size
        helper.set_recalibrators(outcome.recalibrators, outcome.calibrators)
        recal[first:last] = apply(arms[first:last], raw[first:last])
    if not binary:
        return raw, recal
    u = np.random.default_rng([seed, 77]).uniform(size=arms.size)
    return bernoulli_pit(raw, rewards, u), bernoulli_pit(recal, rewards, u)
