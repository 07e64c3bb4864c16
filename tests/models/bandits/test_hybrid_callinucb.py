"""CalLinUCB over the hybrid model (models/bandits/hybrid_callinucb.py): a forecast of known
calibration first, then the pieces the server uses (holdout refits, new arms, state)."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.arms import with_new_arm
from caldec.models.bandits.config import CalLinUCBConfig, LinUCBConfig
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.hybrid_callinucb import HybridCalLinUCB
from caldec.models.errors import ModelInputError

D, M, ARMS = 3, 2, 6


def _truth(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(ARMS, M)), rng.normal(size=(D, M)), 0.3 * rng.normal(size=(ARMS, D))


def _play(policy: HybridCalLinUCB, n: int, noise: float, seed: int = 0):  # type: ignore[no-untyped-def]
    """Rewards of a known hybrid truth with Gaussian noise ``noise``, arms at random; the PIT
    of each reward under the forecast made before it was learned (prequential)."""
    features, shared, own = _truth(seed)
    rng = np.random.default_rng(seed + 100)
    arms, contexts, rewards, pits = [], [], [], []
    for _ in range(n):
        x, arm = rng.normal(size=D), int(rng.integers(ARMS))
        r = float(x @ shared @ features[arm] + x @ own[arm] + noise * rng.normal())
        pits.append(float(policy.pit([arm], [x], [r])[0]))
        policy.update(arm, x, r)
        arms.append(arm), contexts.append(x), rewards.append(r)
    return np.array(arms), np.array(contexts), np.array(rewards), np.array(pits)


def _policy(**kwargs: object) -> HybridCalLinUCB:
    config = CalLinUCBConfig(n_arms=ARMS, n_features=D, n_arm_features=M, **kwargs)  # type: ignore[arg-type]
    return HybridCalLinUCB(config, _truth(0)[0])


@pytest.mark.parametrize("alpha", [0.3, 1.0, 3.0])
@pytest.mark.parametrize("noise", [1.0, 3.0])
def test_a_forecast_c_times_too_narrow_gets_a_c_times_wider_bound(
    alpha: float, noise: float
) -> None:
    """Without estimate_noise the model assumes unit noise: with unit noise its forecast is
    calibrated (the bound stays alpha), with noise 3 the rewards spread three times as wide
    as forecast and the recalibrated bound is about 3 alpha, at every alpha."""
    policy = _policy(alpha=alpha, estimate_noise=False, min_calibration_points=30)
    arms, _, _, pits = _play(policy, 1500, noise)
    assert abs(np.mean(pits <= 0.1) - np.mean(pits >= 0.9)) < 0.05  # symmetric
    policy.fit_recalibration(arms, pits)
    z = policy.effective_z(np.ones(D))
    np.testing.assert_allclose(z / alpha, noise, rtol=0.15)


def test_with_the_noise_estimated_the_forecast_is_calibrated() -> None:
    """A well-specified model (hybrid truth, Gaussian noise, noise estimated): the PITs of
    its forecasts are uniform, so recalibration changes next to nothing."""
    policy = _policy(estimate_noise=True)
    arms, _, _, pits = _play(policy, 1500, noise=3.0)
    assert np.sqrt(np.mean((np.sort(pits) - (np.arange(1500) + 0.5) / 1500) ** 2)) < 0.03
    assert np.all(policy.noise_std() == pytest.approx(3.0, rel=0.1))
    policy.fit_recalibration(arms, pits)
    np.testing.assert_allclose(policy.effective_z(np.ones(D)), 1.0, rtol=0.15)


def test_until_recalibrated_it_scores_as_hybrid_linucb() -> None:
    cal = _policy(estimate_noise=True)
    plain = HybridLinUCB(
        LinUCBConfig(n_arms=ARMS, n_features=D, n_arm_features=M, estimate_noise=True),
        _truth(0)[0],
    )
    arms, contexts, rewards, _ = _play(cal, 200, noise=0.5)
    for arm, x, r in zip(arms, contexts, rewards, strict=True):
        plain.update(int(arm), x, float(r))
    x = np.array([0.3, -1.0, 0.8])
    np.testing.assert_allclose(cal.score(x).ucb, plain.score(x).ucb, rtol=1e-12)


def test_without_the_held_out_rows_is_the_model_that_never_learned_them() -> None:
    """Algorithm 1's D_train model: taking rows out equals never learning them."""
    full = _policy(estimate_noise=True)
    arms, contexts, rewards, _ = _play(full, 300, noise=0.5)
    held = np.arange(300) % 4 == 0
    trained = _policy(estimate_noise=True)
    for arm, x, r in zip(arms[~held], contexts[~held], rewards[~held], strict=True):
        trained.update(int(arm), x, float(r))
    out = full.without(arms[held], contexts[held], rewards[held])
    assert isinstance(out, HybridCalLinUCB) and not out.recalibrators_
    x = np.array([1.0, 0.5, -0.2])
    for a, b in zip(out.predict(x), trained.predict(x), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out.noise_std(), trained.noise_std(), rtol=1e-8)


@pytest.mark.parametrize("estimate_noise", [False, True])
def test_a_new_arm_keeps_the_recalibrator_and_the_state_round_trips(estimate_noise: bool) -> None:
    policy = _policy(estimate_noise=estimate_noise, refactor_every=7)
    arms, contexts, rewards, pits = _play(policy, 400, noise=3.0)
    policy.fit_recalibration(arms, pits)
    grown = with_new_arm(policy, [0.5, 0.5])
    assert isinstance(grown, HybridCalLinUCB)
    x = np.ones(D)
    np.testing.assert_allclose(grown.effective_z(x)[:ARMS], policy.effective_z(x), rtol=1e-12)
    again = HybridCalLinUCB(grown.config).load_state(grown.to_state())
    np.testing.assert_array_equal(again.score(x).ucb, grown.score(x).ucb)
    np.testing.assert_array_equal(again.noise_std(), grown.noise_std())
    for arm, row, r in zip(arms[:20], contexts[:20], rewards[:20], strict=True):
        again.update(int(arm), row, float(r))  # both learn on alike, bit for bit
        grown.update(int(arm), row, float(r))
    np.testing.assert_array_equal(again.score(x).ucb, grown.score(x).ucb)
    np.testing.assert_array_equal(again.noise_std(), grown.noise_std())


def test_a_batch_that_fails_is_taken_back_whole() -> None:
    """The server learns a batch all or nothing: its checkpoint before the batch, two rewards
    learned, a third refused (it would overflow), then restore: the shared part, every arm's
    noise and the scores are what they were, bit for bit."""
    policy = _policy(estimate_noise=True)
    _play(policy, 50, noise=1.0)
    x = np.array([0.2, 0.1, -0.4])
    before = policy.score(x).ucb.copy(), policy.noise_std(), policy.to_state()
    saved = policy.checkpoint([0, 1, 2])
    policy.update(0, x, 5.0).update(1, x, -5.0)
    assert not np.array_equal(policy.score(x).ucb, before[0])
    learned = policy.score(x).ucb.copy()
    with pytest.raises(ModelInputError, match="nothing was learned"):
        policy.update(2, np.full(D, 1e90), 1e90)
    np.testing.assert_array_equal(policy.score(x).ucb, learned)  # the refused one left nothing
    policy.restore(saved)
    np.testing.assert_array_equal(policy.score(x).ucb, before[0])
    np.testing.assert_array_equal(policy.noise_std(), before[1])
    np.testing.assert_array_equal(policy.to_state()["hybrid"]["A0"], before[2]["hybrid"]["A0"])
