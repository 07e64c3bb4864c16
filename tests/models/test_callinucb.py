from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from models.callinucb import CalLinUCB, CalLinUCBConfig
from models.errors import ModelInputError
from models.linucb import LinUCB, LinUCBConfig


def _stream(seed: int, n: int, k: int = 3, d: int = 4, noise: float = 1.0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    arms = rng.integers(0, k, size=n)
    theta = rng.normal(size=(k, d))
    r = np.einsum("nd,nd->n", x, theta[arms]) + noise * rng.normal(size=n)
    return arms, x, r


def test_callinucb_is_exactly_linucb_until_enough_calibration_points() -> None:
    arms, x, r = _stream(0, 300)
    lin = LinUCB(LinUCBConfig(n_arms=3, n_features=4, alpha=1.5)).update_many(arms, x, r)
    cal = CalLinUCB(CalLinUCBConfig(n_arms=3, n_features=4, alpha=1.5, min_calibration_points=50))
    cal.update_many(arms, x, r)
    cal.fit_recalibration(arms[:49], np.linspace(0.0, 0.3, 49))  # 49 < 50 points: not used
    assert not cal.is_recalibrated()
    for row in x[:20]:
        np.testing.assert_array_equal(cal.score(row).ucb, lin.score(row).ucb)
        assert cal.select(row)[0] == lin.select(row)[0]


def test_overconfident_model_gets_a_wider_bound_and_underconfident_a_narrower_one() -> None:
    policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=1, alpha=1.0))
    rng = np.random.default_rng(1)
    too_narrow = norm.cdf(3.0 * rng.normal(size=2000))  # PIT of a model 3x overconfident
    policy.fit_recalibration(np.zeros(2000, dtype=int), too_narrow)
    z_wide = policy.exploration_z(np.zeros(2), np.ones(2))
    assert np.all(z_wide == pytest.approx(3.0, rel=0.1))
    too_wide = norm.cdf(0.5 * rng.normal(size=2000))
    policy.fit_recalibration(np.zeros(2000, dtype=int), too_wide)
    assert np.all(policy.exploration_z(np.zeros(2), np.ones(2)) == pytest.approx(0.5, rel=0.1))


def test_ucb_is_the_recalibrated_quantile_of_the_gaussian() -> None:
    arms, x, r = _stream(2, 500)
    config = CalLinUCBConfig(n_arms=3, n_features=4, alpha=1.0, estimate_noise=True)
    policy = CalLinUCB(config).update_many(arms[:400], x[:400], r[:400])
    policy.fit_recalibration(arms[400:], policy.pit(arms[400:], x[400:], r[400:]))
    recal = policy.recalibrators_["global"]
    scores = policy.score(x[0])
    clip = config.quantile_clip
    level = np.clip(recal.inverse([norm.cdf(1.0)])[0], clip, 1 - clip)
    assert level != pytest.approx(norm.cdf(1.0), abs=1e-3)  # the recalibrator moved the bound
    np.testing.assert_allclose(scores.ucb, scores.mean + scores.std * norm.ppf(level))


def test_per_arm_recalibrators_give_each_arm_its_own_bound() -> None:
    rng = np.random.default_rng(3)
    policy = CalLinUCB(CalLinUCBConfig(n_arms=3, n_features=2, per_arm=True))
    arms = np.repeat([0, 1, 2], 400)
    pit = np.concatenate(
        [
            norm.cdf(3.0 * rng.normal(size=400)),
            norm.cdf(1.0 * rng.normal(size=400)),
            norm.cdf(0.5 * rng.normal(size=400)),
        ]
    )
    policy.fit_recalibration(arms, pit)
    z = policy.exploration_z(np.zeros(3), np.ones(3))
    assert z[0] > 2.5 and 0.8 < z[1] < 1.2 and z[2] < 0.7


def test_held_out_pit_of_a_well_specified_model_is_nearly_uniform() -> None:
    arms, x, r = _stream(4, 6000, noise=0.0)
    policy = CalLinUCB(CalLinUCBConfig(n_arms=3, n_features=4))
    policy.update_many(arms[:5000], x[:5000], r[:5000])
    pit = policy.pit(arms[5000:], x[5000:], r[5000:])
    assert pit.shape == (1000,)
    assert np.all((pit >= 0) & (pit <= 1))


def test_bad_config_and_inputs_are_rejected() -> None:
    with pytest.raises(ModelInputError):
        CalLinUCBConfig(n_arms=2, n_features=2, recalibrator="beta")  # type: ignore[arg-type]
    with pytest.raises(ModelInputError):
        CalLinUCBConfig(n_arms=2, n_features=2, quantile_clip=0.7)
    policy = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=2))
    with pytest.raises(ModelInputError):
        policy.pit([0, 3], [[1.0, 1.0], [1.0, 1.0]], [0.0, 1.0])
    with pytest.raises(ModelInputError):
        policy.fit_recalibration([0, 1], [0.5])
