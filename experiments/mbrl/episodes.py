"""Running a policy in a gymnasium MuJoCo environment and logging its transitions."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from caldec.models.mbrl.transitions import Transitions, make_transitions

Policy = Callable[[np.ndarray[Any, Any]], np.ndarray[Any, Any]]


def make_env(env_id: str, max_steps: int) -> gym.Env[Any, Any]:
    """The gymnasium environment with its time limit set to ``max_steps``."""
    from caldec.experiments.mbrl.cartpole import register

    register()
    return gym.make(env_id, max_episode_steps=max_steps)


def run_episode(
    env: gym.Env[Any, Any],
    policy: Policy,
    seed: int,
    episode: int,
    on_step: Callable[[], None] | None = None,
) -> tuple[Transitions, float]:
    """One episode from ``env.reset(seed=seed)``; returns its transitions and return."""
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list[Any]] = {"obs": [], "act": [], "next_obs": [], "rew": [], "done": []}
    total = 0.0
    while True:
        act = np.asarray(policy(np.asarray(obs, dtype=np.float64)), dtype=np.float64)
        nxt, rew, terminated, truncated, _ = env.step(act.astype(np.float32))
        for key, value in zip(rows, (obs, act, nxt, rew, terminated), strict=True):
            rows[key].append(value)
        total += float(rew)
        obs = nxt
        if on_step is not None:
            on_step()
        if terminated or truncated:
            break
    n = len(rows["rew"])
    transitions = make_transitions(
        np.asarray(rows["obs"]),
        np.asarray(rows["act"]),
        np.asarray(rows["next_obs"]),
        np.asarray(rows["rew"]),
        np.asarray(rows["done"]),
        np.full(n, episode, dtype=np.int64),
    )
    return transitions, total


def uniform_policy(
    low: np.ndarray[Any, Any], high: np.ndarray[Any, Any], rng: np.random.Generator
) -> Policy:
    """Uniform random actions in the box, drawn from ``rng`` (seeded, unlike action_space)."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    return lambda _obs: rng.uniform(lo, hi)
