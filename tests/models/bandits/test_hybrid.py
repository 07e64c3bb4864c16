"""LinUCB with hybrid linear models (models/bandits/hybrid.py): known answers first."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.arms import with_new_arm
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.errors import ModelInputError

D, M = 3, 2


def _config(n_arms: int = 4, **kwargs: object) -> LinUCBConfig:
    return LinUCBConfig(n_arms=n_arms, n_features=D, n_arm_features=M, **kwargs)  # type: ignore[arg-type]


def _joint_ridge(policy: HybridLinUCB, rows: list[tuple[int, np.ndarray, float]], ridge: float):
    """The joint ridge regression over [z_a; one-hot(a) (x) x], solved directly."""
    k, n_arms = D * M, policy.config.n_arms

    def design(arm: int, x: np.ndarray) -> np.ndarray:
        own = np.zeros(n_arms * D)
        own[arm * D : (arm + 1) * D] = x
        return np.concatenate([policy.shared_rows([arm], x[None])[0], own])

    X = np.array([design(a, x) for a, x, _ in rows])
    r = np.array([reward for _, _, reward in rows])
    precision = X.T @ X + ridge * np.eye(k + n_arms * D)
    solution = np.linalg.solve(precision, X.T @ r)
    return solution[:k], solution[k:].reshape(n_arms, D), np.linalg.inv(precision), design


def _stream(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(4, M))
    shared = rng.normal(size=(D, M))
    own = 0.3 * rng.normal(size=(4, D))
    rows = []
    for _ in range(n):
        x = rng.normal(size=D)
        arm = int(rng.integers(4))
        mean = x @ shared @ features[arm] + x @ own[arm]
        rows.append((arm, x, float(mean + 0.1 * rng.normal())))
    return features, rows


@pytest.mark.parametrize(("ridge", "refactor_every"), [(1.0, 256), (0.3, 256), (1.0, 1)])
def test_the_updates_give_the_joint_ridge_regression_and_its_posterior(
    ridge: float, refactor_every: int
) -> None:
    """Algorithm 2's block elimination is the joint ridge fit: the same beta and thetas, and
    each forecast's leverage is [z; x]'s quadratic form in the joint posterior's inverse (with
    Sherman-Morrison updates of each arm's inverse, and with a refactor after every update)."""
    features, rows = _stream(200)
    policy = HybridLinUCB(_config(ridge=ridge, refactor_every=refactor_every), features)
    for arm, x, reward in rows:
        policy.update(arm, x, reward)
    beta, theta, covariance, design = _joint_ridge(policy, rows, ridge)
    np.testing.assert_allclose(policy.beta_, beta, atol=1e-9)
    np.testing.assert_allclose(policy.theta_, theta, atol=1e-9)
    x = np.array([0.5, -1.0, 2.0])
    mean, std = policy.predict(x)
    row_mean, row_std = policy.predict_rows(np.arange(4), np.repeat(x[None], 4, axis=0))
    per_arm_mean, _ = policy.predict(np.repeat(x[None], 4, axis=0))  # (K, d) contexts
    for arm in range(4):
        row = design(arm, x)
        assert mean[arm] == pytest.approx(row @ np.concatenate([beta, theta.ravel()]), abs=1e-9)
        assert std[arm] == pytest.approx(np.sqrt(row @ covariance @ row), rel=1e-9)
    np.testing.assert_allclose(row_mean, mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(row_std, std, rtol=1e-12)
    np.testing.assert_allclose(per_arm_mean, mean, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("scale", [1e3, 1e4])
def test_large_contexts_are_learned_as_the_joint_ridge_regression_says(scale: float) -> None:
    """Contexts of 1e3-1e4 (well inside the default feature_bound 1e9): every reward is
    learned and the fit is still the joint ridge regression (a running inverse made A0
    indefinite here: a review found 220 of 300 rewards refused at 1e4)."""
    features, rows = _stream(300, seed=4)
    rows = [(arm, x * scale, reward) for arm, x, reward in rows]
    policy = HybridLinUCB(_config(), features)
    for arm, x, reward in rows:
        policy.update(arm, x, reward)
    beta, theta, _, design = _joint_ridge(policy, rows, 1.0)
    x = rows[0][1]
    expected = np.array([design(a, x) @ np.concatenate([beta, theta.ravel()]) for a in range(4)])
    np.testing.assert_allclose(policy.predict(x)[0], expected, rtol=1e-6, atol=1e-6)


def test_a_long_stream_keeps_a0_equal_to_its_rebuild() -> None:
    """A0 is rebuilt from the totals every refactor_every updates: after 3,000 updates it is
    what a fresh rebuild gives, to rounding."""
    rng = np.random.default_rng(2)
    policy = HybridLinUCB(_config(refactor_every=64), rng.normal(size=(4, M)))
    for _ in range(3000):
        x = 10.0 * rng.normal(size=D)
        policy.update(int(rng.integers(4)), x, float(rng.normal()))
    a0 = policy.A0_.copy()
    policy.rebuild_shared()
    np.testing.assert_allclose(a0, policy.A0_, rtol=1e-10, atol=1e-10 * np.abs(a0).max())


def test_a_new_arm_is_scored_from_its_features_before_any_reward_of_its_own() -> None:
    """A known bilinear truth, r = x^T W w_a: after rewards of twenty arms, a new arm's
    forecast from its features alone is near x^T W w_new; a disjoint arm knows nothing. (With
    few arms the ridge splits the truth between the shared part and the arms' own parts, which
    can each fit it: the shared part pays once for every arm, so it carries more the more arms
    share it.)"""
    rng = np.random.default_rng(1)
    shared = rng.normal(size=(D, M))
    features = rng.normal(size=(20, M))
    policy = HybridLinUCB(_config(20), features)
    for _ in range(3000):
        x, arm = rng.normal(size=D), int(rng.integers(20))
        policy.update(arm, x, float(x @ shared @ features[arm] + 0.1 * rng.normal()))
    new_features = np.array([0.7, -0.4])
    grown = with_new_arm(policy, new_features)
    new = 20
    for x in rng.normal(size=(5, D)):  # the known arms score as before
        np.testing.assert_allclose(grown.predict(x)[0][:20], policy.predict(x)[0], rtol=1e-12)
    policy = grown  # type: ignore[assignment]
    contexts = rng.normal(size=(50, D))
    truth = contexts @ shared @ new_features
    forecast = np.array([policy.predict(x)[0][new] for x in contexts])
    assert np.sqrt(np.mean((forecast - truth) ** 2)) < 0.2 * np.sqrt(np.mean(truth**2))
    disjoint = LinUCB(LinUCBConfig(n_arms=1, n_features=D, alpha=1.0))
    assert np.all(disjoint.predict(contexts[0])[0] == 0.0)  # what a disjoint new arm knows
    # its bound is narrower than a fresh arm's with no shared knowledge, wider than the known arms'
    _, std = policy.predict(contexts[0])
    assert std[new] > std[:20].max()
    assert std[new] < np.sqrt(contexts[0] @ contexts[0] * (1 + np.sum(new_features**2)))


def test_an_arm_described_anew_is_the_joint_fit_with_its_new_features() -> None:
    """set_arm_features re-reads the arm's evidence through the new features: the model is
    the joint ridge regression of every reward with today's features, and keeps learning."""
    features, rows = _stream(100)
    policy = HybridLinUCB(_config(), features)
    for arm, x, reward in rows:
        policy.update(arm, x, reward)
    policy.set_arm_features(2, [0.0, 3.0])
    beta, theta, covariance, design = _joint_ridge(policy, rows, 1.0)  # with the new features
    np.testing.assert_allclose(policy.beta_, beta, atol=1e-9)
    np.testing.assert_allclose(policy.theta_, theta, atol=1e-9)
    x = np.array([1.0, -0.5, 0.2])
    mean, std = policy.predict(x)
    row = design(2, x)
    assert mean[2] == pytest.approx(row @ np.concatenate([beta, theta.ravel()]), abs=1e-9)
    assert std[2] == pytest.approx(np.sqrt(row @ covariance @ row), rel=1e-9)
    more = _stream(20, seed=8)[1]
    for arm, x, reward in more:
        policy.update(arm, x, reward)
    beta, _, _, _ = _joint_ridge(policy, rows + more, 1.0)
    np.testing.assert_allclose(policy.beta_, beta, atol=1e-9)


def test_the_state_round_trips_and_estimated_noise_follows_the_residuals() -> None:
    features, rows = _stream(300)
    policy = HybridLinUCB(_config(estimate_noise=True), features)
    np.testing.assert_allclose(policy.noise_std(), 1.0)
    for arm, x, reward in rows:
        policy.update(arm, x, reward)
    noise = policy.noise_std()
    assert np.all(noise == noise[0])  # one noise for the shared model
    assert 0.09 < noise[0] < 0.15  # the stream's 0.1, pulled up by the prior 1 of weight 2
    again = HybridLinUCB.from_state(policy.config, policy.to_state())
    x = np.array([0.2, 0.4, -0.1])
    for a, b in zip(policy.predict(x), again.predict(x), strict=True):
        np.testing.assert_array_equal(a, b)  # bit for bit: the state holds what was computed
    assert again.select(x)[0] == policy.select(x)[0]
    for arm, x, reward in rows[:5]:  # and both learn on alike
        policy.update(arm, x, reward)
        again.update(arm, x, reward)
    np.testing.assert_array_equal(policy.predict(x)[0], again.predict(x)[0])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda p: p.update(9, [0.0] * D, 1.0), "arm must be in"),
        (lambda p: p.update(0, [0.0] * (D + 1), 1.0), "context must have shape"),
        (lambda p: p.update(0, [np.nan] * D, 1.0), "finite"),
        (lambda p: p.update(0, [1e200] * D, 1.0), "magnitude"),
        (lambda p: p.update(0, [1e90] * D, 1e90), "overflow"),
        (lambda p: p.update(0, [0.0] * D, float("inf")), "reward must be finite"),
        (lambda p: p.update(0, [0.0] * D, 1e308), "reward must be finite"),
        (lambda p: p.score([1e200] * D), "magnitude"),
        (lambda p: p.predict_rows([0], [[np.nan] * D]), "finite"),
        (lambda p: with_new_arm(p, [1.0]), "arm features must be"),
        (lambda p: with_new_arm(p, [1e308, 0.0]), "arm features must be"),
        (lambda p: with_new_arm(p), "needs its features"),
        (lambda p: p.set_arm_features(7, [0.0, 0.0]), "arm must be in"),
        (lambda p: p.set_arm_features(0, [np.inf, 0.0]), "finite"),
    ],
)
def test_bad_input_is_refused_and_changes_nothing(call, message: str) -> None:  # type: ignore[no-untyped-def]
    features, rows = _stream(20)
    policy = HybridLinUCB(_config(), features)
    for arm, x, reward in rows:
        policy.update(arm, x, reward)
    before = policy.to_state()
    with pytest.raises(ModelInputError, match=message):
        call(policy)
    _assert_same_state(policy.to_state(), before)


def _assert_same_state(after: dict, before: dict) -> None:  # type: ignore[type-arg]
    for key, value in before.items():
        if isinstance(value, dict):
            _assert_same_state(after[key], value)
        else:
            np.testing.assert_array_equal(np.asarray(after[key]), np.asarray(value), err_msg=key)


def test_bad_settings_are_refused() -> None:
    for kwargs in ({"n_arm_features": -1}, {"n_features": 100, "n_arm_features": 50}):
        with pytest.raises(ModelInputError, match="n_arm_features"):
            LinUCBConfig(**{"n_arms": 2, "n_features": 2, **kwargs})  # type: ignore[arg-type]
    with pytest.raises(ModelInputError, match="n_arm_features >= 1"):
        HybridLinUCB(LinUCBConfig(n_arms=2, n_features=2))
    with pytest.raises(ModelInputError, match="4 rows"):
        HybridLinUCB(_config(), np.zeros((3, M)))
