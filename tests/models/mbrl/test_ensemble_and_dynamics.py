"""The probabilistic ensemble, its training, propagation and the CEM agent (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from caldec.models.errors import ModelInputError
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.mbrl.ensemble import EnsembleConfig, GaussianEnsemble
from caldec.models.mbrl.evaluation import calibration_report, k_step_error
from caldec.models.mbrl.mpc import MPCAgent, MPCConfig
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.training import EnsembleTrainer, TrainingConfig, model_inputs
from caldec.models.mbrl.transitions import make_transitions

A = np.array([[0.9, 0.2], [-0.1, 0.8]])
B = np.array([[0.5], [1.0]])


def _linear_system(n: int, noise: float, seed: int):
    """x' = A x + B u + noise, in episodes of 20 steps."""
    rng = np.random.default_rng(seed)
    obs, act, nxt, ep = [], [], [], []
    for e in range(n // 20):
        x = rng.normal(size=2)
        for _ in range(20):
            u = rng.uniform(-1, 1, size=1)
            x2 = A @ x + B @ u + noise * rng.normal(size=2)
            obs.append(x)
            act.append(u)
            nxt.append(x2)
            ep.append(e)
            x = x2
    n = len(obs)
    return make_transitions(
        np.array(obs), np.array(act), np.array(nxt), np.zeros(n), np.zeros(n, bool), np.array(ep)
    )


def _trained(data, epochs: int = 40, seed: int = 0) -> GaussianEnsemble:
    model = GaussianEnsemble(EnsembleConfig(2, 1, ensemble_size=3, hidden=32, layers=2, seed=seed))
    trainer = EnsembleTrainer(model, TrainingConfig(epochs=epochs, batch_size=64))
    losses = trainer.train(
        model_inputs(data.obs, data.act), data.next_obs - data.obs, np.random.default_rng(seed)
    )
    if epochs >= 10:
        assert losses[-1] < losses[0]
    return model


@pytest.fixture(scope="module")
def system():
    data = _linear_system(2000, 0.05, 0)
    return data, _trained(data)


def test_shapes_and_bounded_log_variance() -> None:
    model = GaussianEnsemble(EnsembleConfig(3, 2, ensemble_size=4, hidden=8, layers=2))
    mean, logvar = model(torch.randn(4, 7, 5) * 100)
    assert mean.shape == logvar.shape == (4, 7, 3)
    assert torch.all(logvar <= model.max_logvar + 1e-4)  # soft bounds, as in PETS
    assert torch.all(logvar >= model.min_logvar)
    with pytest.raises(ModelInputError):
        GaussianEnsemble(EnsembleConfig(0, 1))


def test_same_seed_same_ensemble_and_training() -> None:
    data = _linear_system(200, 0.05, 1)
    a, b = _trained(data, epochs=3, seed=5), _trained(data, epochs=3, seed=5)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_ensemble_learns_the_dynamics_and_its_noise(system) -> None:
    data, model = system
    test = _linear_system(400, 0.05, 9)
    dyn = Dynamics(model)
    k = k_step_error(dyn, test, (1, 5))
    assert k["1"] < 0.12  # noise sd 0.05; a naive "no change" predictor is far worse
    naive = float(np.sqrt(np.mean((test.next_obs - test.obs) ** 2)))
    assert k["1"] < naive / 3
    report = calibration_report(dyn, None, test)
    assert 0.05**2 / 4 < report["sharpness"] < 0.05**2 * 6


def test_recalibration_fixes_an_overconfident_model() -> None:
    # fit on nearly noise-free data, then face 4x the noise: overconfident forecasts
    model = _trained(_linear_system(2000, 0.02, 0))
    cal, test = _linear_system(1000, 0.08, 1), _linear_system(1000, 0.08, 2)
    dyn = Dynamics(model)
    from caldec.models.mbrl.evaluation import transition_pits

    recal = DimensionwiseRecalibrator().fit(transition_pits(dyn, cal))
    report = calibration_report(dyn, recal, test)
    assert report["cal_error_recal"] < report["cal_error_raw"] / 4
    # the recalibrated draws are wider than standard normals
    z = recal.sample(torch.Size([20000, 2]), torch.Generator().manual_seed(0))
    assert torch.all(z.std(dim=0) > 1.5)


def test_ds_moment_matching_and_ts_member_assignment(system) -> None:
    _, model = system
    obs, act = torch.randn(6, 2), torch.rand(6, 1)
    members_mu, members_var = Dynamics(model).member_moments(obs, act)
    mu, var = Dynamics(model, "ds").predictive(obs, act)
    assert torch.allclose(mu[0], members_mu.mean(0), atol=1e-6)
    expected = members_var.mean(0) + members_mu.var(0, unbiased=False)
    assert torch.allclose(var[0], expected, atol=1e-6)
    ts = Dynamics(model, "ts")
    mean, _ = ts._moments_for_rows(obs, act)  # row n goes through member n % 3
    for n in range(6):
        assert torch.allclose(mean[n], members_mu[n % 3, n], atol=1e-5)
    with pytest.raises(ModelInputError):
        ts._moments_for_rows(obs[:5], act[:5])


def test_sampling_is_seeded(system) -> None:
    _, model = system
    dyn = Dynamics(model)
    obs, act = torch.zeros(10, 2), torch.zeros(10, 1)
    a = dyn.sample_next(obs, act, torch.Generator().manual_seed(3))
    b = dyn.sample_next(obs, act, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_mpc_agent_drives_the_learned_system_to_the_origin(system) -> None:
    _, model = system

    def reward(obs, act, nxt):
        return -(nxt**2).sum(dim=-1)

    def never(nxt):
        return torch.zeros(nxt.shape[0], dtype=torch.bool)

    agent = MPCAgent(
        Dynamics(model),
        reward,
        never,
        np.array([-1.0]),
        np.array([1.0]),
        MPCConfig(horizon=5, population=60, elites=6, iterations=3, particles=4),
        np.random.default_rng(0),
        torch.Generator().manual_seed(0),
    )
    x = np.array([1.5, -1.5])
    planned = []
    for _ in range(15):
        u = agent.act(x)
        assert -1.0 <= u[0] <= 1.0
        x = A @ x + B @ u
        planned.append(float(np.abs(x).sum()))
    rng = np.random.default_rng(0)
    y = np.array([1.5, -1.5])
    for _ in range(15):
        y = A @ y + B @ rng.uniform(-1, 1, size=1)
    assert planned[-1] < 0.3 < float(np.abs(y).sum())


def test_agent_rejects_bad_settings(system) -> None:
    _, model = system
    args = (lambda o, a, n: n[:, 0], lambda n: n[:, 0] > 0, np.array([-1.0]), np.array([1.0]))
    with pytest.raises(ModelInputError):
        MPCAgent(
            Dynamics(model, "ts"),
            *args,
            MPCConfig(particles=4),
            np.random.default_rng(0),
            torch.Generator(),
        )
    with pytest.raises(ModelInputError):
        MPCAgent(
            Dynamics(model),
            args[0],
            args[1],
            np.array([1.0]),
            np.array([-1.0]),
            MPCConfig(),
            np.random.default_rng(0),
            torch.Generator(),
        )
