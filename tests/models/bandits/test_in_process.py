"""caldec's policies used in process, the MABWiser way (models/bandits/in_process.py)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from caldec.models.bandits.in_process import Bandit
from caldec.models.bandits.offline import LoggedStream, play_candidate
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.errors import ModelInputError

THETA = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.5], [0.3, 0.3, 0.0]])
ARMS = ["a", "b", "c"]


def _play(bandit: Bandit, rounds: int, seed: int = 0, noise: float = 0.3) -> float:
    """Decide, then learn, in batches of 10; the mean regret against the best arm."""
    rng = np.random.default_rng(seed)
    regret = []
    for _ in range(rounds // 10):
        x = rng.normal(size=(10, 3))
        arms = bandit.predict(x)
        means = x @ THETA.T
        chosen = means[np.arange(10), [ARMS.index(a) for a in arms]]
        regret += list(means.max(axis=1) - chosen)
        bandit.partial_fit(arms, chosen + noise * rng.normal(size=10), x)
    return float(np.mean(regret[-200:]))


@pytest.mark.parametrize("algorithm", ["linucb", "callinucb"])
def test_on_a_well_specified_linear_stream_it_learns_the_arms_and_its_regret_falls(
    algorithm: str,
) -> None:
    bandit = Bandit(ARMS, 3, algorithm, seed=0)
    late = _play(bandit, 1500)
    uniform = float(np.mean(np.abs(np.random.default_rng(9).normal(size=(4000, 3)) @ THETA.T)))
    assert late < 0.1 * uniform
    expected = bandit.predict_expectations([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose([[e[a] for a in ARMS] for e in expected],
                               [THETA[:, 0], THETA[:, 1]], atol=0.15)  # fmt: skip
    probabilities = bandit.predict_proba([[1.0, 0.0, 0.0]])[0]
    assert sum(probabilities.values()) == pytest.approx(1.0)


def test_a_callinucb_bandit_refits_on_its_schedule_and_calibrates_a_miscalibrated_stream() -> None:
    """Noise 0.3 where the unestimated prior says 1: the raw forecasts are too wide, and the
    refits (every 50 rewards) are accepted."""
    bandit = Bandit(ARMS, 3, "callinucb", estimate_noise=False, refit_every_n=50, seed=0)
    _play(bandit, 600)
    assert bandit.refits >= 5 and bandit.policy.n_calibration == 600
    assert bandit.policy.model.is_recalibrated()  # type: ignore[attr-defined]


def test_partial_fit_learns_exactly_as_a_candidate_replayed_along_the_same_log() -> None:
    """The same configuration along the same logged rounds (event ids ``round:i``) ends in
    the same model as ``models.bandits.offline.play_candidate``, the server's replay."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, 3))
    actions = rng.integers(0, 3, size=400)
    rewards = (x @ THETA.T)[np.arange(400), actions] + 0.3 * rng.normal(size=400)
    params = {"estimate_noise": False, "refit_every_n": 40, "seed": 2}
    bandit = Bandit(ARMS, 3, "callinucb", **params)
    bandit.fit([ARMS[a] for a in actions], rewards, x)
    config = PolicyConfig(algorithm="callinucb", **params)  # type: ignore[arg-type]
    model = config.new_model(3, 3)
    stream = LoggedStream(x, actions, rewards, [f"round:{i}" for i in range(400)])
    play_candidate(model, config.serving_rules(), stream)
    probe = rng.normal(size=(20, 3))
    mine = [bandit.policy.model.score(p) for p in probe]
    theirs = [model.score(p) for p in probe]
    for a, b in zip(mine, theirs, strict=True):
        np.testing.assert_array_equal(a.ucb, b.ucb)
        np.testing.assert_array_equal(a.expected, b.expected)  # type: ignore[arg-type]


def test_the_same_seed_and_calls_give_the_same_arms() -> None:
    runs = []
    for _ in range(2):
        bandit = Bandit(ARMS, 3, "callinucb", exploration="thompson", seed=4)
        _play(bandit, 100, seed=1)
        runs.append(bandit.predict(np.random.default_rng(2).normal(size=(30, 3))))
    assert runs[0] == runs[1]
    other = Bandit(ARMS, 3, "callinucb", exploration="thompson", seed=5)
    _play(other, 100, seed=1)
    assert other.predict(np.random.default_rng(2).normal(size=(30, 3))) != runs[0]


@pytest.mark.parametrize(
    ("decisions", "rewards", "contexts", "message"),
    [
        (["a", "z"], [1.0, 1.0], [[0.0] * 3] * 2, "unknown arm"),
        (["a", "b"], [1.0, 1e308], [[0.0] * 3] * 2, "reward_range"),
        (["a", "b"], [1.0, float("nan")], [[0.0] * 3] * 2, "reward_range"),
        (["a", "b"], [1.0, 1.0], [[0.0] * 3, [0.0, float("inf"), 0.0]], "finite"),
        (["a", "b"], [1.0, 1.0], [[0.0] * 3, [1e308, 0.0, 0.0]], "within"),
        (["a", "b"], [1.0, 1.0], [[0.0] * 4] * 2, "rows of 3 features"),
        (["a", "b"], [1.0], [[0.0] * 3] * 2, "one row each"),
        (["a\x00"], [1.0], [[0.0] * 3], "unknown arm"),
        ("ab", [1.0, 1.0], [[0.0] * 3] * 2, "not one string"),
    ],
)
def test_a_bad_batch_is_refused_whole_and_changes_nothing(
    decisions: list[str], rewards: list[float], contexts: list[list[float]], message: str
) -> None:
    bandit = Bandit(ARMS, 3, "callinucb", seed=0)
    _play(bandit, 100)
    before = copy.deepcopy(bandit.policy.model.regression_state())  # type: ignore[attr-defined]
    probe = np.random.default_rng(5).normal(size=(5, 3))
    expected = bandit.predict_expectations(probe)
    rounds, window = bandit.rounds, len(bandit.window.event)  # type: ignore[union-attr]
    for call in (bandit.partial_fit, bandit.fit):
        with pytest.raises(ModelInputError, match=message):
            call(decisions, rewards, contexts)
    assert bandit.rounds == rounds and len(bandit.window.event) == window  # type: ignore[union-attr]
    after = bandit.policy.model.regression_state()  # type: ignore[attr-defined]
    assert sorted(after) == sorted(before)
    for key, value in before.items():
        np.testing.assert_array_equal(np.asarray(after[key]), np.asarray(value), err_msg=key)
    assert bandit.predict_expectations(probe) == expected


@pytest.mark.parametrize("algorithm", ["linucb", "callinucb"])
def test_a_hybrid_bandit_learns_the_arms_through_their_features(algorithm: str) -> None:
    """THETA's rows are the arms' features under a shared identity map (r = x . w_a): a hybrid
    bandit with arm_features THETA learns them as the disjoint one does, and its forecasts
    for an arm come from what the others taught the shared part."""
    features = {a: THETA[i].tolist() for i, a in enumerate(ARMS)}
    bandit = Bandit(ARMS, 3, algorithm, model="hybrid", arm_features=features, seed=0)
    late = _play(bandit, 1500)
    uniform = float(np.mean(np.abs(np.random.default_rng(9).normal(size=(4000, 3)) @ THETA.T)))
    assert late < 0.1 * uniform
    expected = bandit.predict_expectations([[1.0, 0.0, 0.0]])[0]
    np.testing.assert_allclose([expected[a] for a in ARMS], THETA[:, 0], atol=0.15)


def test_bad_settings_are_refused_as_the_server_refuses_them() -> None:
    with pytest.raises(ModelInputError, match="distinct"):
        Bandit(["a", "a"], 3)
    with pytest.raises(ModelInputError):
        Bandit(ARMS, 3, "callinucb", alpha=-1.0)
    with pytest.raises(ModelInputError, match="every arm"):
        Bandit(ARMS, 3, model="hybrid", arm_features={"a": [1.0], "b": [1.0]})
    with pytest.raises(ModelInputError, match="needs arm_features"):
        Bandit(ARMS, 3, model="hybrid")
    for bad in (["x"], None, 1.0):
        with pytest.raises(ModelInputError, match="rows of numbers"):
            Bandit(ARMS, 3, model="hybrid", arm_features={a: bad for a in ARMS})
    with pytest.raises(ModelInputError, match="for model 'hybrid'"):
        Bandit(ARMS, 3, arm_features={a: [1.0] for a in ARMS})


def test_the_readme_example_runs_and_prints_what_it_says() -> None:
    readme = (Path(__file__).resolve().parents[3] / "README.md").read_text()
    block = readme.split("## In your own Python (no server)", 1)[1]
    code = block.split("```python\n", 1)[1].split("```", 1)[0]
    printed: list[tuple[object, ...]] = []
    exec(compile(code, "README.md", "exec"), {"print": lambda *a: printed.append(a)})  # noqa: S102
    (expectations,), (proba, refits) = printed
    (row,) = expectations
    assert row["a"] == pytest.approx(1.0, abs=0.2) and row["b"] == pytest.approx(0.0, abs=0.2)
    assert proba[0]["a"] > 0.5 and refits >= 1


def test_what_it_learned_does_not_change_when_the_caller_reuses_its_arrays() -> None:
    bandit = Bandit(ARMS, 3, "callinucb", calibration="holdout", seed=0)
    x = np.random.default_rng(1).normal(size=(50, 3))
    bandit.partial_fit(["a"] * 50, x[:, 0], x)
    kept = np.array(bandit.window.x)  # type: ignore[union-attr]
    x[:] = 7.0
    np.testing.assert_array_equal(np.array(bandit.window.x), kept)  # type: ignore[union-attr]
    assert bandit.fit(["b"], [0.5], [[0.0, 0.0, 0.0]]).refits == 0 and bandit.rounds == 1
