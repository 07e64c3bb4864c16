"""The compiled exploration kernels (models/bandits/exploration_kernels.py) against the numpy
formulas they replace: the same arm for the same randomness, the same probabilities."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.stats import norm

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.exploration import Exploration, choose, eligible_mask, thompson_exact
from caldec.models.bandits.exploration_kernels import softmax_pick
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig


def _recalibrated(n_arms: int = 4, seed: int = 0) -> CalLinUCB:
    """A CalLinUCB whose recalibrator widens its forecasts 2.5 times (a known answer)."""
    rng = np.random.default_rng(seed)
    model = CalLinUCB(CalLinUCBConfig(n_arms=n_arms, n_features=2, min_calibration_points=30))
    for i in range(80):
        arm = i % n_arms
        model.update(arm, rng.normal(size=2), float(rng.normal() + 0.3 * arm))
    model.fit_recalibration(np.zeros(3000, dtype=int), norm.cdf(2.5 * rng.standard_normal(3000)))
    return model


@pytest.mark.parametrize("eligible", [None, [0, 2, 3]])
def test_a_thompson_decision_plays_the_models_own_draw_with_the_exact_probability(
    eligible: list[int] | None,
) -> None:
    model = _recalibrated()
    x = np.array([0.4, -0.3])
    mask = eligible_mask(4, eligible)
    form = model.thompson_transform(x)
    assert form is not None and form.tables  # the recalibrated map is drawn through
    exact = thompson_exact(form, mask)
    assert exact is not None
    arms = set()
    for seed in range(40):
        choice, _ = choose(model, x, Exploration("thompson"), np.random.default_rng(seed), mask)
        direct = model.thompson_draws(x, 1, np.random.default_rng(seed))[0]
        if mask is not None:
            direct = np.where(mask, direct, -np.inf)
        assert choice.arm == int(np.argmax(direct))
        assert np.allclose(choice.probabilities, exact, rtol=0, atol=1e-12)
        assert choice.probability == pytest.approx(exact[choice.arm], abs=1e-12)
        arms.add(choice.arm)
    assert len(arms) > 1  # the check saw more than one winner


def test_the_compiled_softmax_pick_is_the_cumulative_sum_rule() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        ucb = rng.normal(size=6)
        mask = rng.random(6) < 0.7
        mask[rng.integers(6)] = True
        temperature, u = float(rng.uniform(0.05, 2.0)), float(rng.random())
        top = float(ucb[mask].max())
        weights = np.where(mask, np.exp((ucb - top) / temperature), 0.0)
        probs, arm = softmax_pick(ucb, mask, temperature, top, u)
        assert np.allclose(probs, weights / weights.sum(), rtol=1e-12, atol=0)
        expected = int(np.searchsorted(np.cumsum(weights), u * weights.sum(), "right"))
        assert mask[arm]
        if expected < 6:
            assert arm == expected


class _FirstNormals:
    """A generator whose first standard normals are given, the rest from a seeded one."""

    def __init__(self, first: np.ndarray, seed: int) -> None:
        self.first: np.ndarray | None = first
        self.rng = np.random.default_rng(seed)

    def standard_normal(self, size: Any = None) -> Any:
        if self.first is not None:
            out, self.first = self.first.reshape(size), None
            return out
        return self.rng.standard_normal(size)


def test_a_played_arm_whose_exact_probability_underflows_gets_the_monte_carlo_share() -> None:
    """Arm 0's posterior lies ~50 standard deviations below arms 1 and 2: its exact probability
    is 0 to double precision. Forced to win anyway (z = +40 against -40), the logged propensity
    must not be 0 (an importance weight would be infinite): it is the Monte-Carlo share that
    counts the played draw, 1 / draws."""
    rng = np.random.default_rng(0)
    model = LinUCB(LinUCBConfig(n_arms=3, n_features=1))
    for _ in range(50):
        model.update(0, np.ones(1), float(rng.normal()))
        model.update(1, np.ones(1), float(10.0 + rng.normal()))
        model.update(2, np.ones(1), float(10.0 + rng.normal()))
    form = model.thompson_transform(np.ones(1))
    assert form is not None
    exact = thompson_exact(form)
    assert exact is not None and exact[0] == 0.0
    forced = _FirstNormals(np.array([40.0, -40.0, -40.0]), seed=1)
    rule = Exploration("thompson", draws=500)
    choice, _ = choose(model, np.ones(1), rule, lambda: forced)  # type: ignore[arg-type, return-value]
    assert choice.arm == 0
    assert choice.probability == pytest.approx(1 / 500)


FALLBACK_SCRIPT = """
import json, sys
sys.modules["numba"] = None  # as in an install without the `fast` extra: import numba fails
import numpy as np
from tests.models.bandits.test_exploration_kernels import decisions
from caldec.models.bandits import exploration_kernels
assert not exploration_kernels.COMPILED
print(json.dumps(decisions()))
"""


def decisions() -> list[list[Any]]:
    """Thompson and softmax decisions of one recalibrated model for fixed seeds."""
    model = _recalibrated()
    x = np.array([0.4, -0.3])
    out = []
    for rule in ("thompson", "softmax"):
        for seed in range(25):
            choice, _ = choose(model, x, Exploration(rule), np.random.default_rng(seed), None)
            out.append([rule, choice.arm, [round(float(p), 12) for p in choice.probabilities]])
    return out


def test_without_numba_the_same_kernels_run_as_python_with_the_same_decisions() -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    from caldec.models.bandits import exploration_kernels

    assert exploration_kernels.COMPILED  # here numba is installed (the `fast` extra)
    root = Path(__file__).resolve().parents[3]
    result = subprocess.run(
        [sys.executable, "-c", FALLBACK_SCRIPT], cwd=root, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr[-3000:]
    plain = json.loads(result.stdout)
    assert plain == decisions()
    assert {arm for _, arm, _ in plain} != {plain[0][1]}  # more than one arm was played
