"""CalLinUCB on streams whose right answer is known (a well-specified model must look calibrated
and explore like LinUCB; a mis-specified one must be corrected in the right direction)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import kstest, norm

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.bandits.refit import (
    CalibrationLog,
    RefitConfig,
    RefitNotPossible,
    refit_recalibrator,
)
from caldec.models.calibration.metrics import brier_reliability, calibration_error
from caldec.models.errors import ModelInputError


def _stream(seed: int, n: int, k: int = 3, d: int = 4, noise: float = 1.0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    arms = rng.integers(0, k, size=n)
    theta = rng.normal(size=(k, d))
    r = np.einsum("nd,nd->n", x, theta[arms]) + noise * rng.normal(size=n)
    return arms, x, r


def _play(
    config: CalLinUCBConfig, n: int, noise: float, seed: int = 0, every: int = 50
) -> tuple[CalLinUCB, np.ndarray]:
    """A prequential bandit run on a linear-Gaussian stream, refitting like the service: every
    reward trains, and its forecast (made before it was learned) is a calibration point.
    Returns the policy and the prequential PIT values."""
    rng = np.random.default_rng(seed)
    k, d = config.n_arms, config.n_features
    theta = rng.normal(size=(k, d)) / np.sqrt(d)
    policy = CalLinUCB(config)
    events, arms, means, fstds, rewards = [], [], [], [], []
    for t in range(n):
        x = rng.normal(size=d)
        arm, s = policy.select(x, rng)
        r = float(x @ theta[arm] + noise * rng.normal())
        events.append(f"e{t}")
        arms.append(arm)
        means.append(s.mean[arm])
        fstds.append(s.forecast_std[arm])
        rewards.append(r)
        policy.update(arm, x, r)
        if (t + 1) % every == 0:
            log = CalibrationLog(
                events, np.array(arms), np.array(means), np.array(fstds), np.array(rewards)
            )
            try:
                outcome = refit_recalibrator(policy, "0", log, RefitConfig())
            except RefitNotPossible:
                continue
            if outcome.accepted:
                policy.set_recalibrators(outcome.recalibrators, outcome.calibrators)
    pit = norm.cdf((np.array(rewards) - np.array(means)) / np.array(fstds))
    return policy, pit


def test_callinucb_is_exactly_linucb_until_enough_calibration_points() -> None:
    arms, x, r = _stream(0, 300)
    lin = LinUCB(LinUCBConfig(n_arms=3, n_features=4, alpha=1.5, estimate_noise=True))
    lin.update_many(arms, x, r)
    cal = CalLinUCB(
        CalLinUCBConfig(
            n_arms=3, n_features=4, alpha=1.5, estimate_noise=True, min_calibration_points=50
        )
    )
    cal.update_many(arms, x, r)
    cal.fit_recalibration(arms[:49], np.linspace(0.0, 0.3, 49))  # 49 < 50 points: not used
    assert not cal.is_recalibrated()
    for row in x[:20]:
        np.testing.assert_allclose(cal.score(row).ucb, lin.score(row).ucb, rtol=1e-12)
        assert cal.select(row)[0] == lin.select(row)[0]


@pytest.mark.parametrize("score", ["quantile", "scaled", "mean"])
@pytest.mark.parametrize("alpha", [0.3, 1.0, 4.0])
def test_an_identity_recalibrator_gives_linucb_with_the_same_noise_model(
    score: str, alpha: float
) -> None:
    arms, x, r = _stream(1, 400)
    lin = LinUCB(LinUCBConfig(n_arms=3, n_features=4, alpha=alpha, estimate_noise=True))
    lin.update_many(arms, x, r)
    config = CalLinUCBConfig(n_arms=3, n_features=4, alpha=alpha, estimate_noise=True, score=score)
    cal = CalLinUCB(config).update_many(arms, x, r)
    identity = {"forecast": "predictive", "binary": {},
                "continuous": {"global": {"kind": "isotonic", "knots_x": [0.0, 1.0],
                                          "knots_y": [0.0, 1.0], "n_points": 1000}}}  # fmt: skip
    cal.load_recalibrator_state(identity)
    assert cal.is_recalibrated()
    for row in x[:20]:
        np.testing.assert_allclose(cal.score(row).ucb, lin.score(row).ucb, rtol=1e-9)
        np.testing.assert_allclose(cal.effective_z(row), alpha, rtol=1e-9)


def test_held_out_predictive_pits_of_a_well_specified_model_are_uniform() -> None:
    arms, x, r = _stream(4, 6000, noise=0.5)
    policy = CalLinUCB(CalLinUCBConfig(n_arms=3, n_features=4, estimate_noise=True))
    policy.update_many(arms[:3000], x[:3000], r[:3000])
    pit = policy.pit(arms[3000:], x[3000:], r[3000:])  # rewards the model never learned
    assert calibration_error(pit) < 0.05
    assert kstest(pit, "uniform").pvalue > 0.01


def test_prequential_pits_of_a_bandit_run_on_a_well_specified_stream_are_uniform() -> None:
    config = CalLinUCBConfig(n_arms=4, n_features=5, estimate_noise=True)
    _, pit = _play(config, 3000, noise=0.5)
    assert calibration_error(pit[1500:]) < 0.05
    assert kstest(pit[1500:], "uniform").pvalue > 0.01


@pytest.mark.parametrize("alpha", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("score", ["quantile", "scaled"])
def test_the_effective_z_equals_alpha_on_a_well_specified_stream(alpha: float, score: str) -> None:
    config = CalLinUCBConfig(n_arms=4, n_features=5, alpha=alpha, estimate_noise=True, score=score)
    policy, _ = _play(config, 3000, noise=0.5, seed=int(alpha * 10))
    assert policy.is_recalibrated()
    z = policy.effective_z(np.ones(5))
    np.testing.assert_allclose(z, alpha, rtol=0.10)


@pytest.mark.parametrize(("noise", "wider"), [(3.0, True), (0.3, False)])
def test_a_misspecified_noise_scale_moves_the_effective_z_the_right_way(
    noise: float, wider: bool
) -> None:
    """Without ``estimate_noise`` the model assumes unit noise: rewards three times noisier
    must widen the bound about threefold, rewards at 0.3 must narrow it about threefold."""
    config = CalLinUCBConfig(n_arms=4, n_features=5, estimate_noise=False)
    policy, _ = _play(config, 3000, noise=noise, seed=3)
    z = policy.effective_z(np.ones(5))
    np.testing.assert_allclose(z, noise, rtol=0.15)
    assert np.all(z > 1.5) if wider else np.all(z < 0.5)


def test_overconfident_pits_widen_the_bound_and_underconfident_ones_narrow_it() -> None:
    policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=1, alpha=1.0))
    rng = np.random.default_rng(1)
    too_narrow = norm.cdf(3.0 * rng.normal(size=4000))  # PITs of a 3x overconfident forecast
    policy.fit_recalibration(np.zeros(4000, dtype=int), too_narrow)
    np.testing.assert_allclose(policy.effective_z([1.0]), 3.0, rtol=0.1)
    too_wide = norm.cdf(0.5 * rng.normal(size=4000))
    policy.fit_recalibration(np.zeros(4000, dtype=int), too_wide)
    np.testing.assert_allclose(policy.effective_z([1.0]), 0.5, rtol=0.1)


@pytest.mark.parametrize("alpha", [0.3, 1.0, 3.0])
@pytest.mark.parametrize("overconfidence", [1.0, 3.0])
def test_rewards_c_times_wider_than_forecast_give_a_c_times_wider_bound_at_every_alpha(
    alpha: float, overconfidence: float
) -> None:
    """The recalibrated width ``c`` is the forecast's overconfidence whatever alpha is (the
    bound is ``alpha c s``): measured where the quantile_clip does not cut it."""
    policy = CalLinUCB(CalLinUCBConfig(n_arms=1, n_features=1, alpha=alpha))
    pit = norm.cdf(overconfidence * np.random.default_rng(7).normal(size=4000))
    policy.fit_recalibration(np.zeros(4000, dtype=int), pit)
    np.testing.assert_allclose(policy.effective_z([1.0]) / alpha, overconfidence, rtol=0.1)


def test_per_arm_recalibrators_give_each_arm_its_own_bound() -> None:
    rng = np.random.default_rng(3)
    policy = CalLinUCB(CalLinUCBConfig(n_arms=3, n_features=2, per_arm=True))
    arms = np.repeat([0, 1, 2], 2000)
    pit = norm.cdf(np.concatenate([s * rng.normal(size=2000) for s in (3.0, 1.0, 0.5)]))
    policy.fit_recalibration(arms, pit)
    np.testing.assert_allclose(policy.effective_z([1.0, 1.0]), [3.0, 1.0, 0.5], rtol=0.1)


def test_a_biased_forecast_moves_the_recalibrated_expected_reward() -> None:
    """PITs of rewards that land one forecast sd above the mean: the recalibrated expected
    reward is about ``mu + f``."""
    policy = CalLinUCB(CalLinUCBConfig(n_arms=1, n_features=1))
    rng = np.random.default_rng(5)
    policy.fit_recalibration(np.zeros(4000, dtype=int), norm.cdf(1.0 + rng.normal(size=4000)))
    scores = policy.score([1.0])
    assert scores.expected is not None and scores.forecast_std is not None
    shift = (scores.expected - scores.mean) / scores.forecast_std
    np.testing.assert_allclose(shift, 1.0, atol=0.1)


@pytest.mark.parametrize("kind", ["platt", "isotonic"])
def test_platt_and_isotonic_lower_the_held_out_brier_calibration_of_binary_rewards(
    kind: str,
) -> None:
    """0/1 rewards with ``P(r = 1) = sigmoid(4 x . theta)``: the linear probability model is
    miscalibrated (too timid in the middle, outside [0, 1] at the ends)."""
    rng = np.random.default_rng(6)
    n, d = 6000, 3
    x = np.column_stack([np.ones(n), rng.normal(size=(n, d - 1))])
    theta = np.array([0.0, 1.0, -0.7])
    r = (rng.uniform(size=n) < 1.0 / (1.0 + np.exp(-4.0 * x @ theta))).astype(float)
    arms = np.zeros(n, dtype=int)
    config = CalLinUCBConfig(n_arms=1, n_features=d, reward_type="binary", binary_recalibrator=kind)
    policy = CalLinUCB(config).update_many(arms[:2000], x[:2000], r[:2000])
    mean, _ = policy.forecast_rows(arms, x)
    prob = np.clip(mean, 0.0, 1.0)
    policy.fit_binary_calibration(arms[2000:4000], prob[2000:4000], r[2000:4000])
    raw = brier_reliability(prob[4000:], r[4000:])
    recal = brier_reliability(policy.calibrated_probability(arms[4000:], prob[4000:]), r[4000:])
    assert raw > 0.005
    assert recal < 0.5 * raw


@pytest.mark.parametrize("alpha", [0.0, 0.1])
def test_binary_scores_use_the_calibrated_probability(alpha: float) -> None:
    """The expected reward is g(mu) and the bound g(mu + alpha s) (``score="quantile"``): the
    calibration map applied to the mean and to the mean's upper quantile."""
    config = CalLinUCBConfig(n_arms=2, n_features=1, reward_type="binary", alpha=alpha)
    policy = CalLinUCB(config)
    p = np.tile([0.2, 0.4, 0.6, 0.8], 100)
    y = (np.random.default_rng(7).uniform(size=p.size) < np.clip(2 * p - 0.5, 0, 1)).astype(float)
    policy.fit_binary_calibration(np.zeros(p.size, dtype=int), p, y)
    policy.theta_[:] = [[0.8], [0.6]]
    scores = policy.score([1.0])
    assert scores.expected is not None
    np.testing.assert_allclose(
        scores.expected, policy.calibrated_probability([0, 1], [0.8, 0.6]), atol=1e-12
    )
    assert scores.expected[0] > 0.9 and scores.expected[1] > 0.6
    # untrained arms (A = I): the mean's std is 1 for x = 1, so the bound is g(mu + alpha)
    np.testing.assert_allclose(scores.std, [1.0, 1.0])
    bound = policy.calibrated_probability([0, 1], [0.8 + alpha, 0.6 + alpha])
    np.testing.assert_allclose(scores.ucb, bound, atol=1e-12)
    if alpha > 0:
        assert np.all(scores.ucb > scores.expected)  # the map rises: exploration widens it


def test_auto_reward_type_waits_then_picks_binary_and_a_non_binary_reward_ends_it() -> None:
    config = CalLinUCBConfig(n_arms=2, n_features=1, reward_type="auto", auto_binary_after=50)
    policy = CalLinUCB(config)
    for t in range(49):
        policy.update(t % 2, [1.0], float(t % 3 == 0))
    assert policy.reward_type() is None
    with pytest.raises(RefitNotPossible, match="not decided"):
        log = CalibrationLog(["a"] * 10, np.zeros(10, int), np.zeros(10), np.ones(10), np.zeros(10))
        refit_recalibrator(policy, "0", log, RefitConfig())
    policy.update(0, [1.0], 1.0)
    assert policy.reward_type() == "binary"
    policy.update(0, [1.0], 0.5)
    assert policy.reward_type() == "continuous"
    for _ in range(100):
        policy.update(1, [1.0], 1.0)
    assert policy.reward_type() == "continuous"  # for good
    restored = CalLinUCB.from_state(config, policy.to_state())
    assert restored.reward_type() == "continuous"


def test_without_equals_a_model_that_never_learned_those_rows() -> None:
    arms, x, r = _stream(8, 500)
    config = CalLinUCBConfig(n_arms=3, n_features=4, estimate_noise=True)
    full = CalLinUCB(config).update_many(arms, x, r)
    keep = np.arange(500) % 5 != 0
    partial = CalLinUCB(config).update_many(arms[keep], x[keep], r[keep])
    taken_out = full.without(arms[~keep], x[~keep], r[~keep])
    for row in x[:10]:
        np.testing.assert_allclose(taken_out.score(row).ucb, partial.score(row).ucb, rtol=1e-8)
    np.testing.assert_allclose(taken_out.noise_var_, partial.noise_var_, rtol=1e-8)


def test_recalibrators_of_the_old_mean_posterior_forecast_are_not_loaded() -> None:
    config = CalLinUCBConfig(n_arms=2, n_features=1)
    old = {"global": {"kind": "isotonic", "knots_x": [0.0, 1.0], "knots_y": [0.0, 1.0],
                      "n_points": 100}}  # fmt: skip
    policy = CalLinUCB(config).load_recalibrator_state(old)
    assert not policy.is_recalibrated() and not policy.recalibrators_


def test_bad_config_and_inputs_are_rejected() -> None:
    for bad in (
        {"recalibrator": "beta"},
        {"binary_recalibrator": "beta"},
        {"reward_type": "ordinal"},
        {"score": "max"},
        {"quantile_clip": 0.7},
        {"auto_binary_after": 0},
    ):
        with pytest.raises(ModelInputError):
            CalLinUCBConfig(n_arms=2, n_features=2, **bad)  # type: ignore[arg-type]
    policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=2))
    with pytest.raises(ModelInputError):
        policy.pit([0, 3], [[1.0, 1.0], [1.0, 1.0]], [0.0, 1.0])
    with pytest.raises(ModelInputError):
        policy.fit_recalibration([0, 1], [0.5])
    with pytest.raises(ModelInputError):
        policy.fit_binary_calibration([0, 1], [0.5, 0.5], [0.0, 2.0])


def test_a_reward_whose_square_overflows_is_refused_before_anything_changes() -> None:
    policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=2, estimate_noise=True))
    policy.update(0, [1.0, 0.0], 1.0)
    state = policy.to_state()
    with pytest.raises(ModelInputError):
        policy.update(0, [1.0, 0.0], 1e200)
    for key, value in policy.to_state().items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, state[key])
    assert np.all(np.isfinite(policy.noise_var_))
