"""A candidate played along a log (models/bandits/offline.py)."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.offline import LoggedStream, play_candidate
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.serving import ServedPolicy

PARAMS = {
    "alpha": 1.0, "ridge": 1.0, "estimate_noise": True, "refactor_every": 256,
    "refit_every_n": 50, "calibration_window": 500,
}  # fmt: skip


def _log(
    exploration: dict[str, object], algorithm: str, n: int = 600
) -> tuple[LoggedStream, np.ndarray]:
    rng = np.random.default_rng(0)
    theta = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, -0.2], [0.5, 0.5, 0.0]])
    config = PolicyConfig(algorithm=algorithm, **{**PARAMS, **exploration})  # type: ignore[arg-type]
    policy = ServedPolicy(model=config.new_model(3, 3), serving=config.serving_rules())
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
    config = PolicyConfig(**{**PARAMS, **exploration})  # type: ignore[arg-type]
    dist = play_candidate(config.new_model(3, 3), config.serving_rules(), stream)
    assert np.allclose(dist[np.arange(len(logged)), stream.actions], logged, rtol=0, atol=1e-12)
    assert np.allclose(dist.sum(axis=1), 1.0)


def test_a_callinucb_candidate_recalibrates_along_the_log() -> None:
    # the log's noise is 0.3, and without the noise estimate the forecast assumes 1: far too
    # wide, so the PIT values pile up near 0.5 and the recalibrator fit along the log (on the
    # forecasts the candidate made before learning each logged reward) must map 0.05 and 0.95
    # far inwards of themselves, and keep the median
    stream, _ = _log({"exploration": "epsilon"}, "linucb")
    params = {**PARAMS, "exploration": "epsilon", "estimate_noise": False}
    config = PolicyConfig(algorithm="callinucb", min_calibration_points=30, **params)  # type: ignore[arg-type]
    model = config.new_model(3, 3)
    play_candidate(model, config.serving_rules(), stream)
    assert model.is_recalibrated()  # type: ignore[attr-defined]
    low, mid, high = model.recalibrated_pit([0, 0, 0], [0.05, 0.5, 0.95])  # type: ignore[attr-defined]
    assert low < 0.01 and high > 0.99
    assert mid == pytest.approx(0.5, abs=0.1)
    fresh = config.new_model(3, 3)
    assert fresh.recalibrated_pit([0], [0.05])[0] == 0.05  # type: ignore[attr-defined]
