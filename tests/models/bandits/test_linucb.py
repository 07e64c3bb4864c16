from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.errors import ModelInputError


def _stream(seed: int, n: int, k: int, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    arms = rng.integers(0, k, size=n)
    theta = rng.normal(size=(k, d))
    rewards = np.einsum("nd,nd->n", x, theta[arms]) + 0.3 * rng.normal(size=n)
    return arms, x, rewards


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 120),
    k=st.integers(1, 4),
    d=st.integers(1, 6),
    ridge=st.floats(0.1, 10.0),
    refactor_every=st.integers(1, 50),
)
def test_incremental_updates_equal_batch_ridge_regression(
    seed: int, n: int, k: int, d: int, ridge: float, refactor_every: int
) -> None:
    arms, x, rewards = _stream(seed, n, k, d)
    policy = LinUCB(
        LinUCBConfig(n_arms=k, n_features=d, ridge=ridge, refactor_every=refactor_every)
    )
    policy.update_many(arms, x, rewards)
    for a in range(k):
        xa, ra = x[arms == a], rewards[arms == a]
        gram = ridge * np.eye(d) + xa.T @ xa
        np.testing.assert_allclose(
            policy.theta_[a], np.linalg.solve(gram, xa.T @ ra), rtol=1e-7, atol=1e-9
        )
        np.testing.assert_allclose(policy.A_inv_[a], np.linalg.inv(gram), rtol=1e-7, atol=1e-10)
        assert policy.n_[a] == len(ra)


def test_chunked_updates_equal_one_update() -> None:
    arms, x, rewards = _stream(1, 300, 3, 5)
    whole = LinUCB(LinUCBConfig(n_arms=3, n_features=5)).update_many(arms, x, rewards)
    chunked = LinUCB(LinUCBConfig(n_arms=3, n_features=5))
    for start in range(0, 300, 37):
        chunked.update_many(
            arms[start : start + 37], x[start : start + 37], rewards[start : start + 37]
        )
    for key, value in whole.to_state().items():
        np.testing.assert_array_equal(value, chunked.to_state()[key])


def test_refactor_bounds_rounding_error_over_long_streams() -> None:
    arms, x, rewards = _stream(2, 5000, 1, 8)
    policy = LinUCB(LinUCBConfig(n_arms=1, n_features=8, refactor_every=100))
    policy.update_many(arms, x, rewards)
    np.testing.assert_allclose(policy.A_inv_[0] @ policy.A_[0], np.eye(8), atol=1e-10)


def test_shared_context_scores_like_the_same_context_per_arm() -> None:
    arms, x, rewards = _stream(3, 200, 4, 3)
    policy = LinUCB(LinUCBConfig(n_arms=4, n_features=3)).update_many(arms, x, rewards)
    shared = policy.score(x[0])
    per_arm = policy.score(np.tile(x[0], (4, 1)))
    np.testing.assert_allclose(shared.ucb, per_arm.ucb)


def test_score_is_mean_plus_alpha_std_and_select_takes_the_argmax() -> None:
    arms, x, rewards = _stream(4, 200, 4, 3)
    policy = LinUCB(LinUCBConfig(n_arms=4, n_features=3, alpha=2.0)).update_many(arms, x, rewards)
    scores = policy.score(x[1])
    np.testing.assert_allclose(scores.ucb, scores.mean + 2.0 * scores.std)
    arm, _ = policy.select(x[1])
    assert arm == int(np.argmax(scores.ucb))


def test_ties_are_broken_by_the_injected_generator_reproducibly() -> None:
    policy = LinUCB(LinUCBConfig(n_arms=5, n_features=2))
    picks = [policy.select([1.0, 0.0], np.random.default_rng(s))[0] for s in range(40)]
    again = [policy.select([1.0, 0.0], np.random.default_rng(s))[0] for s in range(40)]
    assert picks == again
    assert len(set(picks)) > 1  # a fresh policy ties every arm; the generator spreads them
    assert policy.select([1.0, 0.0])[0] == 0


def test_noise_estimate_recovers_the_reward_noise() -> None:
    rng = np.random.default_rng(5)
    x = rng.normal(size=(4000, 4))
    rewards = x @ np.array([1.0, -1.0, 0.5, 0.0]) + 0.5 * rng.normal(size=4000)
    policy = LinUCB(LinUCBConfig(n_arms=1, n_features=4, estimate_noise=True))
    policy.update_many(np.zeros(4000, dtype=int), x, rewards)
    assert policy.noise_std()[0] == pytest.approx(0.5, rel=0.05)
    plain = LinUCB(LinUCBConfig(n_arms=1, n_features=4)).update_many(
        np.zeros(4000, dtype=int), x, rewards
    )
    assert policy.score(x[0]).std[0] == pytest.approx(0.5 * plain.score(x[0]).std[0], rel=0.05)


@pytest.mark.parametrize(
    "call",
    [
        lambda p: p.score([1.0, np.nan]),
        lambda p: p.score([1.0, 2.0, 3.0]),
        lambda p: p.update(2, [1.0, 2.0], 1.0),
        lambda p: p.update(0, [1.0, 2.0], float("inf")),
        lambda p: p.update(0, [1.0, np.inf], 1.0),
        lambda p: p.update_many([0, 1], [[1.0, 2.0]], [1.0, 2.0]),
        lambda p: p.update_many([0, 5], [[1.0, 2.0], [1.0, 2.0]], [1.0, 2.0]),
    ],
)
def test_bad_input_raises_model_input_error_and_changes_nothing(call: object) -> None:
    policy = LinUCB(LinUCBConfig(n_arms=2, n_features=2))
    before = {k: v.copy() for k, v in policy.to_state().items()}
    with pytest.raises(ModelInputError):
        call(policy)  # type: ignore[operator]
    for key, value in policy.to_state().items():
        np.testing.assert_array_equal(value, before[key])


@pytest.mark.parametrize(
    "kwargs",
    [{"n_arms": 0}, {"n_features": 0}, {"alpha": -1.0}, {"ridge": 0.0}, {"refactor_every": 0}],
)
def test_invalid_config_is_rejected(kwargs: dict[str, float]) -> None:
    values = {"n_arms": 2, "n_features": 2, **kwargs}
    with pytest.raises(ModelInputError):
        LinUCBConfig(**values)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- finiteness
def _state(model: LinUCB) -> dict[str, np.ndarray]:
    """Everything an update changes, derived caches included."""
    state = {k: np.array(v, copy=True) for k, v in model.regression_state().items()}
    state["mass"] = model.mass_.copy()
    state["noise_std"] = np.array(model.noise_std(), copy=True)
    return state


@pytest.mark.parametrize("cls", ["linucb", "callinucb"])
def test_an_update_that_would_overflow_is_refused_and_changes_nothing(cls: str) -> None:
    from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig

    def make(**kw: object) -> LinUCB:
        if cls == "linucb":
            return LinUCB(LinUCBConfig(n_arms=2, n_features=2, **kw))  # type: ignore[arg-type]
        return CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=2, **kw))  # type: ignore[arg-type]

    model = make(ridge=1e6, refactor_every=1, estimate_noise=True)
    model.update(1, [0.5, -0.2], 0.3)
    before = _state(model)
    sigma = model.noise_std()
    for context, reward in (([1e155, 0.0], 0.0), ([1.0, 0.0], 1e200), ([np.nan, 0.0], 1.0)):
        with pytest.raises(ModelInputError):
            model.update(0, context, reward)
    # a context that fits once but whose second update would overflow the arm's A
    model.update(0, [1e154, 0.0], 0.0)
    middle = _state(model)
    with pytest.raises(ModelInputError, match="overflow"):
        model.update(0, [1e154, 0.0], 0.0)
    after = _state(model)
    for name in after:
        np.testing.assert_array_equal(after[name], middle[name], err_msg=name)
        assert np.isfinite(after[name]).all(), name
    np.testing.assert_array_equal(after["A"][1], before["A"][1])  # the other arm untouched
    np.testing.assert_array_equal(model.noise_std()[1], sigma[1])


def test_scores_that_overflow_are_refused_not_chosen_from() -> None:
    model = LinUCB(LinUCBConfig(n_arms=3, n_features=2))
    model.update(0, [1.0, 0.0], 1e150)
    with pytest.raises(ModelInputError, match="overflow"):
        model.select([1e200, 1e200], np.random.default_rng(0))
    arm, scores = model.select([1.0, 0.0], np.random.default_rng(0))
    assert arm == 0 and np.isfinite(scores.ucb).all()


@pytest.mark.parametrize("cls", ["linucb", "callinucb"])
def test_checkpoint_and_restore_put_back_exactly_the_arms_state(cls: str) -> None:
    from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig

    rng = np.random.default_rng(3)
    kw = {"n_arms": 3, "n_features": 4, "refactor_every": 3, "estimate_noise": True}
    model = LinUCB(LinUCBConfig(**kw)) if cls == "linucb" else CalLinUCB(CalLinUCBConfig(**kw))
    for _ in range(20):
        model.update(int(rng.integers(3)), rng.normal(size=4), float(rng.normal()))
    before = _state(model)
    saved = model.checkpoint([0, 2])
    for _ in range(10):
        model.update(int(rng.choice([0, 2])), rng.normal(size=4), float(rng.normal()) + 3.0)
    assert not np.array_equal(_state(model)["b"], before["b"])
    model.restore(saved)
    for name, value in _state(model).items():
        np.testing.assert_array_equal(value, before[name], err_msg=name)
    probe = rng.normal(size=4)
    fresh = type(model)(model.config).load_state(model.regression_state())
    np.testing.assert_array_equal(model.score(probe).ucb, fresh.score(probe).ucb)


def test_the_checked_path_learns_what_the_fast_path_learns() -> None:
    """Updates near the float range go through the checked path; on data both can take they
    must learn the same thing. Every other update here goes the checked path's rebuild branch
    (the running inverse unusable: A^-1 recomputed from A by Cholesky)."""
    rng = np.random.default_rng(5)
    fast = LinUCB(LinUCBConfig(n_arms=1, n_features=3, refactor_every=4))
    checked = LinUCB(LinUCBConfig(n_arms=1, n_features=3, refactor_every=4))
    rebuilt = 0
    for step in range(12):
        x, r = rng.normal(size=3), float(rng.normal())
        fast.update(0, x, r)
        a_inv_x = checked.A_inv_[0] @ x
        denom = float("nan") if step % 2 else 1.0 + float(x @ a_inv_x)
        rebuilt += step % 2
        checked._learn_checked(0, x, r, a_inv_x, denom)
    assert rebuilt == 6
    for name, value in _state(fast).items():
        if name != "since_refactor":  # the rebuild refactors at once
            np.testing.assert_allclose(_state(checked)[name], value, rtol=1e-9, err_msg=name)
