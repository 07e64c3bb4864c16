"""A candidate played along a log (models/bandits/offline.py)."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.factory import new_model
from caldec.models.bandits.offline import LoggedStream, play_candidate
from caldec.models.bandits.serving import ServedPolicy, ServingRules

PARAMS = {
    "alpha": 1.0, "ridge": 1.0, "estimate_noise": True, "refactor_every": 256,
    "refit_every_n": 50, "calibration_window": 500,
}  # fmt: skip


def _log(
    exploration: dict[str, object], algorithm: str, n: int = 600
) -> tuple[LoggedStream, np.ndarray]:
    rng = np.random.default_rng(0)
    theta = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, -0.2], [0.5, 0.5, 0.0]])
    params = {**PARAMS, **exploration}
    policy = ServedPolicy(model=new_model(algorithm, 3, 3, params), serving=ServingRules.of(params))
    xs, arms, rewards, probs, events = [], [], [], [], []
    for t in range(n):
        x = rng.normal(size=3)
        choice, _ = policy.choose(x, f"e{t}")
        r = float(theta[choice.arm] @ x + rng.normal(scale=0.3))
        policy.learn(choice.arm, x, r)  # LinUCB: nothing to recalibrate
        xs.append(x)
        arms.append(choice.arm)
        rewards.append(r)
        probs.append(choice.probability)
        events.append(f"e{t}")
    stream = LoggedStream(np.array(xs), np.array(arms), np.array(rewards), events)
    return stream, np.array(probs)


@pytest.mark.parametrize(
    "exploration",
    [{"exploration": "epsilon", "epsilon": 0.2}, {"exploration": "softmax", "temperature": 0.3},
     {"exploration": "thompson", "thompson_draws": 200}, {"exploration": "ucb"}],
)  # fmt: skip
def test_the_logging_policy_replayed_on_its_own_log_gives_back_its_logged_probabilities(
    exploration: dict[str, object],
) -> None:
    stream, logged = _log(exploration, "linucb")
    params = {**PARAMS, **exploration}
    dist = play_candidate(new_model("linucb", 3, 3, params), ServingRules.of(params), stream)
    assert np.allclose(dist[np.arange(len(logged)), stream.actions], logged, rtol=0, atol=1e-12)
    assert np.allclose(dist.sum(axis=1), 1.0)


def test_a_callinucb_candidate_recalibrates_along_the_log() -> None:
    stream, _ = _log({"exploration": "epsilon"}, "linucb")
    params = {**PARAMS, "exploration": "epsilon", "min_calibration_points": 30}
    model = new_model("callinucb", 3, 3, params)
    play_candidate(model, ServingRules.of(params), stream)
    assert model.is_recalibrated()  # type: ignore[attr-defined]
