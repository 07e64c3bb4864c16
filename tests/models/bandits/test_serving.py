"""The serving rules and their driver, on streams whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.refit import RefitNotPossible
from caldec.models.bandits.serving import ServedPolicy, ServingRules
from caldec.models.calibration.metrics import calibration_error, gaussian_pit


def _served(rules: ServingRules, *, k: int = 3, d: int = 4, alpha: float = 1.0) -> ServedPolicy:
    config = CalLinUCBConfig(n_arms=k, n_features=d, alpha=alpha, estimate_noise=True)
    model = CalLinUCB(config)
    return ServedPolicy(model=model, serving=rules)


def test_rules_read_stored_parameters_and_give_older_policies_the_defaults() -> None:
    stored = {
        "calibration": "holdout",
        "calibration_fraction": 0.3,
        "calibration_window": 500,
        "calibration_eval_fraction": 0.4,
        "refit_every_n": 7,
        "refit_every_seconds": 12.5,
        "refit_mode": "inline",
        "seed": 11,
    }
    rules = PolicyConfig.from_stored("callinucb", stored).serving_rules()
    assert (rules.calibration, rules.calibration_fraction, rules.calibration_window) == (
        "holdout", 0.3, 500,
    )  # fmt: skip
    assert (rules.refit_every_n, rules.refit_every_seconds, rules.refit_mode, rules.seed) == (
        7, 12.5, "inline", 11,
    )  # fmt: skip
    assert rules.refit_config.eval_fraction == 0.4 and not rules.prequential
    # a parameter it does not name is the algorithm's default
    default = PolicyConfig.from_stored("callinucb", {}).serving_rules()
    assert default == PolicyConfig(algorithm="callinucb").serving_rules()
    assert rules.holdout_salt(42) == "11:42"  # a new partition per refit, fixed per replay


def test_ties_are_broken_by_the_event_and_the_seed_only() -> None:
    def chosen(seed: int, event: str) -> int:
        model = LinUCB(LinUCBConfig(n_arms=8, n_features=2))  # untrained: every arm ties
        policy = ServedPolicy(model=model, serving=ServingRules(seed=seed))
        return policy.decide(np.ones(2), event)[0]

    assert chosen(0, "e1") == chosen(0, "e1")  # the same in every process and replay
    picks = {chosen(0, f"e{i}") for i in range(40)}
    assert len(picks) > 4  # a real draw among the tied arms, not always the first
    assert [chosen(0, f"e{i}") for i in range(20)] != [chosen(1, f"e{i}") for i in range(20)]


def test_every_reward_trains_and_only_observed_rewards_of_callinucb_calibrate() -> None:
    policy = _served(ServingRules())
    x = np.ones(4)
    policy.learn(0, x, 1.0, position=5)
    policy.learn(1, x, 0.5, source="default", position=3)  # a default reward: trains only
    assert policy.model.to_state()["n"].tolist() == [1, 1, 0]
    assert policy.n_calibration == 1 and policy.updates_since_version == 2
    assert policy.log_position == 5  # the newest position, whatever the order of calls
    lin = ServedPolicy(model=LinUCB(LinUCBConfig(n_arms=2, n_features=4)), serving=ServingRules())
    lin.learn(0, x, 1.0)
    assert lin.n_calibration == 0 and not lin.recalibrates and not lin.inline_refit_due()
    # a legacy withheld holdout event neither trains nor calibrates
    holdout = _served(ServingRules(calibration="holdout"))
    before = holdout.model.to_state()["b"].copy()
    holdout.learn(0, x, 1.0, is_calibration=True)
    assert np.array_equal(holdout.model.to_state()["b"], before) and holdout.n_calibration == 0


def test_the_triggers_fire_at_the_nth_point_or_after_the_interval() -> None:
    policy = _served(ServingRules(refit_every_n=3, refit_every_seconds=60.0, refit_mode="inline"))
    x = np.ones(4)
    for i in range(2):
        policy.learn(0, x, float(i))
    assert not policy.inline_refit_due() and not policy.background_refit_due(10.0)
    assert policy.background_refit_due(61.0)  # time with some points pending
    policy.learn(0, x, 2.0)
    assert policy.inline_refit_due() and policy.background_refit_due(0.0)
    policy.refit_mark = policy.n_calibration
    assert not policy.background_refit_due(1e9)  # nothing pending: no refit however late
    background = _served(ServingRules(refit_every_n=1))
    background.learn(0, x, 1.0)
    assert not background.inline_refit_due() and background.background_refit_due(0.0)


def _play(policy: ServedPolicy, n: int, noise: float, seed: int = 0) -> None:
    """A prequential run on a linear-Gaussian stream, refitting at every trigger."""
    rng = np.random.default_rng(seed)
    k, d = policy.model.config.n_arms, policy.model.config.n_features
    theta = rng.normal(size=(k, d)) / np.sqrt(d)
    events, arms, means, fstds, rewards = [], [], [], [], []
    for t in range(n):
        x = rng.normal(size=d)
        event = f"e{t}"
        arm, s = policy.decide(x, event)
        r = float(x @ theta[arm] + noise * rng.normal())
        events.append(event)
        arms.append(arm)
        means.append(s.mean[arm])
        fstds.append(s.forecast_std[arm])
        rewards.append(r)
        policy.learn(arm, x, r)
        if not policy.inline_refit_due():
            continue
        policy.refit_mark = policy.n_calibration
        model = policy.model
        assert isinstance(model, CalLinUCB)
        log = policy.calibration_log(
            model,
            events,
            np.array(arms),
            np.array(rewards),
            forecasts=(np.array(means), np.array(fstds)),
            n_calibration=policy.n_calibration,
        )
        try:
            outcome = policy.fit_candidate(model, log)
        except RefitNotPossible:
            continue
        if outcome.accepted:
            policy.adopt(outcome)


@pytest.mark.parametrize("noise", [0.25, 1.0, 3.0])
def test_a_well_specified_stream_stays_calibrated_through_the_driver(noise: float) -> None:
    policy = _served(ServingRules(refit_every_n=100, refit_mode="inline"))
    _play(policy, 1200, noise)
    model = policy.model
    assert isinstance(model, CalLinUCB) and model.is_recalibrated()
    rng = np.random.default_rng(99)
    k, d = model.config.n_arms, model.config.n_features
    theta = np.random.default_rng(0).normal(size=(k, d)) / np.sqrt(d)
    x = rng.normal(size=(2000, d))
    arm = rng.integers(0, k, size=2000)
    mean, fstd = model.forecast_rows(arm, x)
    y = np.einsum("nd,nd->n", x, theta[arm]) + noise * rng.normal(size=2000)
    raw = gaussian_pit(mean, fstd, y)
    assert calibration_error(raw) < 0.01  # the model is right: its forecasts are calibrated
    # and stay near it: an isotonic fit on ~750 points costs a little (a miscalibrated
    # forecaster of this stream scores ~0.8)
    assert calibration_error(model.recalibrated_pit(arm, raw)) < 0.03


def test_an_overconfident_forecast_is_recalibrated_through_the_driver() -> None:
    # the policy believes the noise is 1 (no noise estimate) while it is 3: the driver's refits
    # must widen the forecast until the held-out PIT values are near uniform
    model = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=3, estimate_noise=False))
    policy = ServedPolicy(model=model, serving=ServingRules(refit_every_n=100, refit_mode="inline"))
    _play(policy, 1500, noise=3.0, seed=1)
    rng = np.random.default_rng(5)
    theta = np.random.default_rng(1).normal(size=(2, 3)) / np.sqrt(3)
    x = rng.normal(size=(3000, 3))
    arm = rng.integers(0, 2, size=3000)
    mean, fstd = model.forecast_rows(arm, x)
    y = np.einsum("nd,nd->n", x, theta[arm]) + 3.0 * rng.normal(size=3000)
    raw = gaussian_pit(mean, fstd, y)
    recal = model.recalibrated_pit(arm, raw)
    assert calibration_error(raw) > 0.02
    assert calibration_error(recal) < calibration_error(raw) / 4
