"""Reward and termination functions of gymnasium's MuJoCo tasks, and each task's settings.

The planner scores imagined transitions with these plain functions of ``(obs, act, next_obs)``
(batched torch tensors), written from gymnasium 1.x's ``*_v5.py`` sources:

- ``InvertedPendulum-v5``: reward 1 while ``|angle| <= 0.2`` (``next_obs[1]``), else the episode
  terminates with reward 0. Exact.
- ``HalfCheetah-v5``: ``x_velocity - 0.1 |a|^2``. Gymnasium's ``x_velocity`` is the x
  displacement over ``dt``; the observation holds the x velocity ``qvel[0]`` at the next state
  (``next_obs[8]``), which we use instead [ours: as the PETS code does with its own observation].
- ``Pusher-v5``: ``-|object - goal| - 0.5 |object - tips_arm| - 0.1 |a|^2`` on the next
  observation's body positions. Exact.
- ``Reacher-v5``: ``-|fingertip - target| - |a|^2``; the observation holds the x-y part of the
  difference (the z part is constant). Exact up to that.
- ``caldec/CartpoleSwingup-v0`` (our model file, ``experiments/mbrl/cartpole.py``): the PETS
  code's ``exp(-|tip - (0, 0.6)|^2 / 0.6^2) - 0.01 |a|^2``. Exact.

Settings per task (``TaskSettings``): Cartpole, HalfCheetah and Pusher are the [code] values of
docs/paper-notes.md, section 5 (Cartpole's trial count, 15, is ours), Reacher is the PETS
code's, and InvertedPendulum (not in the paper) is ours and small.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from caldec.models.errors import ModelInputError
from caldec.models.mbrl.mpc import RewardFn, TerminationFn


@dataclass(frozen=True)
class TaskSettings:
    trials: int
    steps_per_trial: int
    horizon: int
    population: int
    elites: int
    iterations: int
    hidden: int
    layers: int
    particles: int = 20
    epochs: int = 5
    source: str = "ours"


@dataclass(frozen=True)
class Task:
    env_id: str
    reward: RewardFn
    termination: TerminationFn
    settings: TaskSettings


def _never(next_obs: torch.Tensor) -> torch.Tensor:
    return torch.zeros(next_obs.shape[0], dtype=torch.bool, device=next_obs.device)


def _control_cost(act: torch.Tensor, weight: float) -> torch.Tensor:
    return weight * (act**2).sum(dim=-1)


def pendulum_termination(next_obs: torch.Tensor) -> torch.Tensor:
    """InvertedPendulum-v5 terminates when the pole angle leaves [-0.2, 0.2] or is not finite."""
    finite = torch.isfinite(next_obs).all(dim=-1)
    out: torch.Tensor = ~finite | (next_obs[:, 1].abs() > 0.2)
    return out


def pendulum_reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    alive: torch.Tensor = ~pendulum_termination(next_obs)
    return alive.to(next_obs.dtype)


def cartpole_reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    length = 0.6
    tip_x = next_obs[:, 0] - length * torch.sin(next_obs[:, 1])
    tip_z = -length * torch.cos(next_obs[:, 1])
    dist2 = tip_x**2 + (tip_z - length) ** 2
    return torch.exp(-dist2 / length**2) - _control_cost(act, 0.01)


def cheetah_reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    return next_obs[:, 8] - _control_cost(act, 0.1)


def pusher_reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    tips, obj, goal = next_obs[:, 14:17], next_obs[:, 17:20], next_obs[:, 20:23]
    near: torch.Tensor = torch.linalg.vector_norm(obj - tips, dim=-1)
    dist: torch.Tensor = torch.linalg.vector_norm(obj - goal, dim=-1)
    return -dist - 0.5 * near - _control_cost(act, 0.1)


def reacher_reward(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    dist: torch.Tensor = torch.linalg.vector_norm(next_obs[:, 8:10], dim=-1)
    return -dist - _control_cost(act, 1.0)


TASKS: dict[str, Task] = {
    "caldec/CartpoleSwingup-v0": Task(
        "caldec/CartpoleSwingup-v0",
        cartpole_reward,
        _never,
        TaskSettings(
            trials=15,
            steps_per_trial=200,
            horizon=25,
            population=400,
            elites=40,
            iterations=5,
            hidden=500,
            layers=3,
            source="code",
        ),
    ),
    "InvertedPendulum-v5": Task(
        "InvertedPendulum-v5",
        pendulum_reward,
        pendulum_termination,
        TaskSettings(
            trials=8,
            steps_per_trial=200,
            horizon=15,
            population=60,
            elites=6,
            iterations=3,
            hidden=64,
            layers=2,
            particles=10,
            epochs=25,
            source="ours",
        ),
    ),
    "HalfCheetah-v5": Task(
        "HalfCheetah-v5",
        cheetah_reward,
        _never,
        TaskSettings(
            trials=300,
            steps_per_trial=1000,
            horizon=30,
            population=500,
            elites=50,
            iterations=5,
            hidden=200,
            layers=4,
            source="code",
        ),
    ),
    "Pusher-v5": Task(
        "Pusher-v5",
        pusher_reward,
        _never,
        TaskSettings(
            trials=100,
            steps_per_trial=150,
            horizon=25,
            population=500,
            elites=50,
            iterations=5,
            hidden=200,
            layers=3,
            source="code",
        ),
    ),
    "Reacher-v5": Task(
        "Reacher-v5",
        reacher_reward,
        _never,
        TaskSettings(
            trials=100,
            steps_per_trial=150,
            horizon=25,
            population=400,
            elites=40,
            iterations=5,
            hidden=200,
            layers=4,
            source="PETS code",
        ),
    ),
}


def get_task(env_id: str) -> Task:
    """The task for a gymnasium id; raises ``ModelInputError`` for one we have no functions for.

    >>> get_task("HalfCheetah-v5").settings.horizon
    30
    """
    try:
        return TASKS[env_id]
    except KeyError:
        known = ", ".join(sorted(TASKS))
        raise ModelInputError(f"unknown task {env_id!r}; known: {known}") from None
