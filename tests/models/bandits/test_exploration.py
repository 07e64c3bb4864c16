"""Exploration rules and the probabilities they log (models/bandits/exploration.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.exploration import (
    Exploration,
    choose,
    distribution,
    eligible_mask,
    thompson_exact,
    thompson_shares,
)
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.serving import ServedPolicy
from caldec.models.errors import ModelInputError


def _trained(alpha: float = 1.0, n_arms: int = 3, seed: int = 0) -> LinUCB:
    rng = np.random.default_rng(seed)
    model = LinUCB(LinUCBConfig(n_arms=n_arms, n_features=2, alpha=alpha))
    theta = np.array([[1.0, 0.0], [0.8, 0.3], [0.2, 0.9]])[:n_arms]
    for _ in range(60):
        arm = int(rng.integers(n_arms))
        x = rng.normal(size=2)
        model.update(arm, x, float(theta[arm] @ x + rng.normal(scale=0.5)))
    return model


def _frequencies(model: LinUCB, x: np.ndarray, exploration: Exploration, n: int) -> np.ndarray:
    counts = np.zeros(model.config.n_arms)
    for seed in range(n):
        choice, _ = choose(model, x, exploration, np.random.default_rng(seed))
        counts[choice.arm] += 1
    return counts / n


def test_ucb_probability_is_one_for_a_unique_best_arm_and_the_tie_share_for_a_tie() -> None:
    model = _trained()
    x = np.array([1.0, 0.5])
    choice, scores = choose(model, x, Exploration("ucb"), np.random.default_rng(0))
    assert choice.arm == int(np.argmax(scores.ucb))
    assert choice.probability == 1.0
    fresh = LinUCB(LinUCBConfig(n_arms=4, n_features=2))  # every arm scores the same
    shares = [choose(fresh, x, Exploration("ucb"), np.random.default_rng(s)) for s in range(400)]
    assert {c.probability for c, _ in shares} == {0.25}
    assert np.allclose(np.bincount([c.arm for c, _ in shares], minlength=4) / 400, 0.25, atol=0.07)


def test_ucb_chooses_exactly_what_linucb_select_chooses() -> None:
    fresh = LinUCB(LinUCBConfig(n_arms=5, n_features=2))
    for seed in range(50):
        expected, _ = fresh.select(np.ones(2), np.random.default_rng(seed))
        choice, _ = choose(fresh, np.ones(2), Exploration("ucb"), np.random.default_rng(seed))
        assert choice.arm == expected


@pytest.mark.parametrize("epsilon", [0.1, 0.5])
def test_epsilon_greedy_probabilities_are_exact_and_match_the_frequencies(epsilon: float) -> None:
    model = _trained()
    x = np.array([1.0, 0.5])
    rule = Exploration("epsilon", epsilon=epsilon)
    probs = distribution(model, x, rule)
    best = int(np.argmax(model.score(x).ucb))
    expected = np.full(3, epsilon / 3)
    expected[best] += 1 - epsilon
    assert np.allclose(probs, expected)
    assert np.allclose(_frequencies(model, x, rule, 4000), expected, atol=0.03)


def test_softmax_probabilities_follow_the_formula_and_match_the_frequencies() -> None:
    model = _trained()
    x = np.array([1.0, 0.5])
    rule = Exploration("softmax", temperature=0.5)
    ucb = model.score(x).ucb
    expected = np.exp(ucb / 0.5) / np.exp(ucb / 0.5).sum()
    assert np.allclose(distribution(model, x, rule), expected)
    assert np.allclose(_frequencies(model, x, rule, 4000), expected, atol=0.03)
    for seed in range(20):
        choice, _ = choose(model, x, rule, np.random.default_rng(seed))
        assert choice.probability == pytest.approx(expected[choice.arm])


def test_thompson_probability_estimates_the_known_two_arm_answer() -> None:
    model = _trained(n_arms=2)
    x = np.array([0.3, 1.0])
    mean, std = model.predict(x)
    exact = norm.cdf((mean[0] - mean[1]) / np.hypot(std[0], std[1]))  # P(draw_0 > draw_1)
    rule = Exploration("thompson", draws=20_000)
    probs = distribution(model, x, rule, rng=np.random.default_rng(1))
    assert probs[0] == pytest.approx(exact, abs=0.015)
    freq = _frequencies(model, x, Exploration("thompson", draws=50), 3000)
    assert freq[0] == pytest.approx(exact, abs=0.03)


def test_thompson_probability_is_exact_for_gaussian_posteriors() -> None:
    """Two arms have a closed form; with five, a million draws agree to 0.002."""
    model = _trained(n_arms=2)
    x = np.array([0.3, 1.0])
    mean, std = model.predict(x)
    form = model.thompson_transform(x)
    assert form is not None
    exact = thompson_exact(form)
    assert exact is not None
    assert exact[0] == pytest.approx(norm.cdf((mean[0] - mean[1]) / np.hypot(*std)), abs=1e-6)
    five = LinUCB(LinUCBConfig(n_arms=5, n_features=2))
    rng = np.random.default_rng(4)
    for _ in range(40):
        a = int(rng.integers(5))
        five.update(a, rng.normal(size=2), float(rng.normal() + 0.3 * a))
    x5 = np.array([0.5, -0.2])
    form5 = five.thompson_transform(x5)
    assert form5 is not None
    exact5 = thompson_exact(form5)
    assert exact5 is not None
    draws = five.thompson_draws(x5, 1_000_000, np.random.default_rng(5))
    assert np.allclose(exact5, thompson_shares(draws), atol=0.002)


def test_thompson_probability_is_exact_for_a_recalibrated_posterior() -> None:
    rng = np.random.default_rng(0)
    model = _callinucb_with(norm.cdf(3.0 * rng.standard_normal(3000)))
    for i in range(40):
        model.update(i % 2, np.array([1.0]), float(rng.normal() + 0.5 * (i % 2)))
    x = np.array([1.0])
    form = model.thompson_transform(x)
    assert form is not None and form.tables  # the recalibrator's map is used
    exact = thompson_exact(form)
    assert exact is not None
    draws = model.thompson_draws(x, 1_000_000, np.random.default_rng(2))
    assert np.allclose(exact, thompson_shares(draws), atol=0.003)


def test_thompson_logged_probabilities_give_unbiased_importance_weights() -> None:
    """The propensity is what off-policy evaluation divides by: averaged over decisions,
    ``1{played a} / p(a)`` must be 1 for every arm."""
    model = _trained()
    x = np.array([0.2, 0.4])
    weights = np.zeros(3)
    n = 6000
    for seed in range(n):
        choice, _ = choose(model, x, Exploration("thompson"), np.random.default_rng(seed))
        weights[choice.arm] += 1.0 / choice.probability
    assert np.allclose(weights / n, 1.0, atol=0.08)


@pytest.mark.parametrize("kind", ["ucb", "epsilon", "softmax", "thompson"])
def test_an_ineligible_arm_is_never_chosen_and_has_probability_zero(kind: str) -> None:
    model = _trained()
    x = np.array([1.0, 0.5])
    best = int(np.argmax(model.score(x).ucb))
    eligible = [a for a in range(3) if a != best]
    mask = eligible_mask(3, eligible)
    for seed in range(200):
        choice, _ = choose(
            model, x, Exploration(kind, epsilon=0.5), np.random.default_rng(seed), mask
        )
        assert choice.arm in eligible
        assert choice.probabilities[best] == 0.0
        assert choice.probabilities.sum() == pytest.approx(1.0)


def test_a_seed_reproduces_the_decision_and_its_probability() -> None:
    policy = ServedPolicy(
        model=_trained(),
        serving=PolicyConfig(exploration="thompson", thompson_draws=200).serving_rules(),
    )
    a, _ = policy.choose(np.array([0.1, 0.2]), "event-7")
    b, _ = policy.choose(np.array([0.1, 0.2]), "event-7")
    assert (a.arm, a.probability) == (b.arm, b.probability)


def test_bad_exploration_settings_are_refused() -> None:
    for bad in ({"kind": "greedy"}, {"epsilon": 1.5}, {"temperature": 0.0}, {"draws": 0}):
        with pytest.raises(ModelInputError):
            Exploration(**bad)  # type: ignore[arg-type]
    with pytest.raises(ModelInputError):
        eligible_mask(3, [])


def _callinucb_with(pit: np.ndarray) -> CalLinUCB:
    model = CalLinUCB(CalLinUCBConfig(n_arms=2, n_features=1, min_calibration_points=30))
    model.fit_recalibration(np.zeros(pit.size, dtype=int), pit)
    return model


def test_thompson_draws_of_a_calibrated_forecast_are_linucbs() -> None:
    """Known answer: PIT values of a well-specified forecast are uniform, the recalibrator is
    about the identity, and the recalibrated posterior is LinUCB's N(mu, s^2)."""
    model = _callinucb_with(np.random.default_rng(0).uniform(size=2000))
    draws = model.thompson_draws(np.array([1.0]), 40_000, np.random.default_rng(1))
    mean, std = LinUCB.predict(model, np.array([1.0]))
    assert np.allclose(draws.mean(axis=0), mean, atol=0.03)
    assert np.allclose(draws.std(axis=0) / std, 1.0, atol=0.05)


def test_thompson_draws_widen_where_the_forecast_was_overconfident() -> None:
    """Rewards spread three times wider than forecast: PIT values pile up at 0 and 1, and the
    recalibrated posterior is about three times as wide."""
    rng = np.random.default_rng(0)
    pit = norm.cdf(3.0 * rng.standard_normal(3000))
    model = _callinucb_with(pit)
    draws = model.thompson_draws(np.array([1.0]), 40_000, np.random.default_rng(1))
    _, std = LinUCB.predict(model, np.array([1.0]))
    ratio = draws.std(axis=0) / std
    assert np.all((ratio > 2.6) & (ratio < 3.4))


def test_the_played_thompson_draw_is_the_models_own_draw() -> None:
    from caldec.models.bandits.exploration import draw_from

    rng = np.random.default_rng(0)
    model = _callinucb_with(norm.cdf(2.0 * rng.standard_normal(2000)))
    x = np.array([0.7])
    form = model.thompson_transform(x)
    assert form is not None
    direct = model.thompson_draws(x, 1, np.random.default_rng(9))
    assert np.allclose(draw_from(form, np.random.default_rng(9)), direct, rtol=0, atol=1e-12)
