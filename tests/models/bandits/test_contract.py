"""Contract tests run over every policy kind (river's ``checks`` style)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.persistence import decode_state, encode_state


def _data(seed: int = 0, n: int = 400, k: int = 3, d: int = 4):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    arms = rng.integers(0, k, size=n)
    r = x.sum(axis=1) * (arms + 1) + rng.normal(size=n)
    return arms, x, r


def _linucb() -> LinUCB:
    return LinUCB(LinUCBConfig(n_arms=3, n_features=4, estimate_noise=True))


def _callinucb(per_arm: bool = False, kind: str = "isotonic") -> Callable[[], LinUCB]:
    def make() -> LinUCB:
        policy = CalLinUCB(
            CalLinUCBConfig(
                n_arms=3,
                n_features=4,
                per_arm=per_arm,
                recalibrator=kind,
                min_calibration_points=10,
            )
        )  # type: ignore[arg-type]
        arms, x, r = _data(seed=9)
        return policy.fit_recalibration(arms, np.clip(np.abs(np.sin(r)), 0, 1))

    return make


def _binary_callinucb() -> LinUCB:
    policy = CalLinUCB(
        CalLinUCBConfig(
            n_arms=3, n_features=4, reward_type="binary", estimate_noise=True,
            min_calibration_points=10,
        )
    )  # fmt: skip
    rng = np.random.default_rng(9)
    prob = rng.uniform(size=200)
    y = (rng.uniform(size=200) < prob).astype(float)
    return policy.fit_binary_calibration(rng.integers(0, 3, 200), prob, y)


POLICIES = {
    "linucb": _linucb,
    "callinucb-binary": _binary_callinucb,
    "callinucb-global": _callinucb(),
    "callinucb-per-arm": _callinucb(per_arm=True),
    "callinucb-sigmoid": _callinucb(kind="sigmoid"),
}


@pytest.fixture(params=sorted(POLICIES))
def make_policy(request: pytest.FixtureRequest) -> Callable[[], LinUCB]:
    return POLICIES[request.param]


def test_update_returns_self_and_does_not_mutate_inputs(make_policy: Callable[[], LinUCB]) -> None:
    policy = make_policy()
    arms, x, r = _data()
    x_copy, r_copy = x.copy(), r.copy()
    assert policy.update(int(arms[0]), x[0], float(r[0])) is policy
    assert policy.update_many(arms, x, r) is policy
    np.testing.assert_array_equal(x, x_copy)
    np.testing.assert_array_equal(r, r_copy)
    context = x[0].copy()
    policy.score(context)
    np.testing.assert_array_equal(context, x[0])


def test_same_inputs_give_the_same_output(make_policy: Callable[[], LinUCB]) -> None:
    arms, x, r = _data()
    a, b = make_policy().update_many(arms, x, r), make_policy().update_many(arms, x, r)
    for row in x[:10]:
        assert (
            a.select(row, np.random.default_rng(1))[0] == b.select(row, np.random.default_rng(1))[0]
        )
        np.testing.assert_array_equal(a.score(row).ucb, b.score(row).ucb)


def test_state_round_trips_through_bytes(make_policy: Callable[[], LinUCB]) -> None:
    arms, x, r = _data()
    policy = make_policy().update_many(arms[:200], x[:200], r[:200])
    restored = type(policy).from_state(policy.config, decode_state(encode_state(policy.to_state())))  # type: ignore[arg-type]
    for row in x[:10]:
        np.testing.assert_array_equal(policy.score(row).ucb, restored.score(row).ucb)
    # and they keep learning identically
    policy.update_many(arms[200:], x[200:], r[200:])
    restored.update_many(arms[200:], x[200:], r[200:])
    for key, value in policy.regression_state().items():
        np.testing.assert_array_equal(value, restored.regression_state()[key])


def test_state_of_another_shape_is_refused(make_policy: Callable[[], LinUCB]) -> None:
    other = LinUCB(LinUCBConfig(n_arms=2, n_features=4))
    with pytest.raises(ValueError):
        make_policy().load_state(other.to_state())
