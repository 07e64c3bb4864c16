"""Off-policy estimators against brute force and against a log whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.errors import ModelInputError
from caldec.models.ope.estimators import (
    BootstrapConfig,
    LoggedFeedback,
    bootstrap_interval,
    diagnose,
    estimate,
    evaluate_candidate,
    round_terms,
)
from caldec.models.ope.reward_model import cross_fitted_rewards


def _tiny() -> tuple[LoggedFeedback, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    n, k = 40, 3
    pscores = rng.uniform(0.2, 0.9, size=n)
    log = LoggedFeedback.of(rng.integers(0, k, n), rng.normal(size=n), pscores, k)
    pi = rng.dirichlet(np.ones(k), size=n)
    q = rng.normal(size=(n, k))
    return log, pi, q


def test_every_estimator_equals_its_formula_computed_round_by_round() -> None:
    log, pi, q = _tiny()
    dm = ips = dr = wsum = wr = 0.0
    for i in range(log.n):
        a, r, p = log.actions[i], log.rewards[i], log.pscores[i]
        w = pi[i, a] / p
        direct = sum(pi[i, b] * q[i, b] for b in range(log.n_actions))
        dm += direct
        ips += w * r
        dr += direct + w * (r - q[i, a])
        wsum += w
        wr += w * r
    n = log.n
    expected = {"dm": dm / n, "ips": ips / n, "snips": wr / wsum, "dr": dr / n}
    for name, value in expected.items():
        assert estimate(name, log, pi, q).value == pytest.approx(value, rel=1e-12)


def test_the_effective_sample_size_is_kishs() -> None:
    log, pi, q = _tiny()
    w = np.array([pi[i, log.actions[i]] / log.pscores[i] for i in range(log.n)])
    assert estimate("ips", log, pi).ess == pytest.approx(w.sum() ** 2 / (w**2).sum())
    assert estimate("dm", log, pi, q).ess == log.n


def test_the_row_bootstrap_equals_a_brute_force_resampling_loop() -> None:
    log, pi, _ = _tiny()
    u, v = round_terms("snips", log, pi, None)
    config = BootstrapConfig(n_resamples=200, seed=5)
    low, high = bootstrap_interval(u, v, config)
    rng = np.random.default_rng(5)
    stats = []
    for _ in range(200):
        idx = rng.integers(0, log.n, size=log.n)
        stats.append(u[idx].sum() / v[idx].sum())
    assert (low, high) == pytest.approx(tuple(np.percentile(stats, [2.5, 97.5])), rel=1e-12)


def test_the_block_bootstrap_is_as_wide_as_the_row_bootstrap() -> None:
    rng = np.random.default_rng(0)
    u = rng.exponential(size=50_000)
    v = np.ones_like(u)
    rows = bootstrap_interval(u, v, BootstrapConfig(n_resamples=400, max_blocks=100_000))
    blocks = bootstrap_interval(u, v, BootstrapConfig(n_resamples=400, max_blocks=500))
    assert (blocks[1] - blocks[0]) / (rows[1] - rows[0]) == pytest.approx(1.0, abs=0.2)


def _known_log(n: int, seed: int) -> tuple[LoggedFeedback, np.ndarray, np.ndarray, float]:
    """Three actions with known mean rewards, a logging policy that prefers action 0, a
    candidate that prefers action 2: its true value is known in closed form."""
    rng = np.random.default_rng(seed)
    means = np.array([0.2, 0.5, 0.7])
    logging = np.array([0.6, 0.3, 0.1])
    actions = rng.choice(3, size=n, p=logging)
    rewards = (rng.uniform(size=n) < means[actions]).astype(float)
    log = LoggedFeedback.of(actions, rewards, logging[actions], 3)
    candidate = np.tile([0.1, 0.2, 0.7], (n, 1))
    truth = float(candidate[0] @ means)
    x = np.ones((n, 1))
    q = cross_fitted_rewards(x, actions, rewards, 3, rng=np.random.default_rng(seed))
    return log, candidate, q, truth


@pytest.mark.parametrize("name", ["dm", "ips", "snips", "dr"])
def test_every_estimator_recovers_a_known_value_within_its_interval(name: str) -> None:
    log, candidate, q, truth = _known_log(20_000, seed=1)
    est = estimate(name, log, candidate, q, BootstrapConfig(n_resamples=300))
    assert est.value == pytest.approx(truth, abs=0.02)
    if name != "dm":  # DM's interval holds the reward model fixed (estimators.py says so)
        assert est.low <= truth <= est.high and est.high - est.low < 0.06


def test_the_interval_covers_the_truth_about_as_often_as_it_says() -> None:
    covered = 0
    for seed in range(60):
        log, candidate, _, truth = _known_log(1500, seed)
        est = estimate("snips", log, candidate, None, BootstrapConfig(n_resamples=200, level=0.9))
        covered += est.low <= truth <= est.high
    assert 0.78 <= covered / 60 <= 0.98


def test_a_candidate_on_actions_the_log_never_took_is_warned_about() -> None:
    log = LoggedFeedback.of([0, 1, 0, 1], [1.0, 0.0, 1.0, 0.0], [0.5] * 4, 3)
    candidate = np.tile([0.0, 0.5, 0.5], (4, 1))
    diag = diagnose(log, candidate)
    assert diag.untried_mass == pytest.approx(0.5)
    assert any("never took" in w for w in diag.warnings)
    tiny = LoggedFeedback.of([0, 1], [1.0, 0.0], [1e-5, 0.5], 2)
    assert any("below" in w for w in diagnose(tiny, np.tile([0.5, 0.5], (2, 1))).warnings)


def test_a_deterministic_log_warns_and_trusts_no_estimate_of_another_policy() -> None:
    """A UCB-like logger (every propensity 1) cannot evaluate a uniform candidate: 5/6 of its
    probability sits on arms the logger could not choose in that round."""
    rng = np.random.default_rng(0)
    n, k = 2000, 6
    actions = rng.integers(0, k, size=n)
    log = LoggedFeedback.of(actions, rng.uniform(size=n), np.ones(n), k)
    uniform = np.full((n, k), 1.0 / k)
    result = evaluate_candidate(log, uniform, None, ("ips", "snips"))
    diag = result["diagnostics"]
    assert diag["unsupported_mass"] == pytest.approx(5 / 6) and diag["deterministic_share"] == 1
    assert not diag["trusted"] and any(w.startswith("not trusted") for w in diag["warnings"])
    assert all(not est["trusted"] for est in result["estimates"].values())
    # the logger itself is supported everywhere, even on a deterministic log
    own = np.eye(k)[actions]
    assert evaluate_candidate(log, own, None, ("ips",))["diagnostics"]["trusted"]


def test_support_comes_from_the_loggers_kept_distribution_round_by_round() -> None:
    """Round 0's logger gave arm 2 probability 0 (kept); round 1's distribution was not kept
    and its propensity is 0.5, so every arm is taken as possible there."""
    dist = np.array([[0.5, 0.5, 0.0], [np.nan, np.nan, np.nan]])
    log = LoggedFeedback.of([0, 1], [1.0, 0.0], [0.5, 0.5], 3, logged_dist=dist)
    assert log.support().tolist() == [[True, True, False], [True, True, True]]
    candidate = np.array([[0.0, 0.5, 0.5], [0.0, 0.0, 1.0]])
    diag = diagnose(log, candidate)
    assert diag.unsupported_mass == pytest.approx(0.25) and not diag.trusted
    with pytest.raises(ModelInputError, match="logged_dist"):
        LoggedFeedback.of([0], [1.0], [0.5], 3, logged_dist=[[0.5, 0.5]])


def test_an_exploring_log_is_trusted_and_its_interval_covers_the_truth() -> None:
    log, candidate, q, truth = _known_log(20_000, seed=3)
    result = evaluate_candidate(log, candidate, q, ("snips", "dr"), BootstrapConfig(300))
    assert result["diagnostics"]["trusted"] and result["diagnostics"]["unsupported_mass"] == 0
    for est in result["estimates"].values():
        assert est["trusted"] and est["low"] <= truth <= est["high"]


@pytest.mark.parametrize(
    ("actions", "rewards", "pscores"),
    [
        ([0, 1], [1.0, float("nan")], [0.5, 0.5]),
        ([0, 1], [1.0, 0.0], [0.0, 0.5]),
        ([0, 1], [1.0, 0.0], [0.5, 1.5]),
        ([0, 5], [1.0, 0.0], [0.5, 0.5]),
        ([0.5, 1], [1.0, 0.0], [0.5, 0.5]),
        ([0, 1], [1e308, float("inf")], [0.5, 0.5]),
        ([], [], []),
    ],
)
def test_a_bad_log_is_refused_with_a_clear_error(
    actions: list[float], rewards: list[float], pscores: list[float]
) -> None:
    with pytest.raises(ModelInputError):
        LoggedFeedback.of(np.asarray(actions), rewards, pscores, 2)


def test_a_bad_candidate_distribution_is_refused() -> None:
    log, pi, q = _tiny()
    with pytest.raises(ModelInputError):
        estimate("ips", log, pi * 2)
    with pytest.raises(ModelInputError):
        estimate("dr", log, pi)  # needs a reward model
    with pytest.raises(ModelInputError):
        evaluate_candidate(log, pi, q, estimators=("magic",))
