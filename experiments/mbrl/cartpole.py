"""A cart-pole swing-up like the paper's Cartpole (PETS): gymnasium ``caldec/CartpoleSwingup-v0``.

The model file (``assets/cartpole_swingup.xml``) is ours [ours: the paper's is not part of
gymnasium]: rail +-2.5 m, pole 0.6 m hanging down at angle 0, motor gear 30 on actions in
[-3, 3], RK4 at 10 ms with a frame skip of 5 (dt = 0.05 s). Observation ``[x, theta, x', theta']``,
reset noise N(0, 0.1) on positions and velocities, no termination; 200 steps per trial.
Reward as in the PETS code: ``exp(-|tip - (0, 0.6)|^2 / 0.6^2) - 0.01 |a|^2`` with the tip at
``(x - 0.6 sin theta, -0.6 cos theta)``, so an upright pole over the origin earns 1 a step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.spaces import Box

ENV_ID = "caldec/CartpoleSwingup-v0"
POLE_LENGTH = 0.6
_XML = Path(__file__).with_name("assets") / "cartpole_swingup.xml"


class CartpoleSwingupEnv(MujocoEnv):
    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 20}

    def __init__(self, reset_noise_scale: float = 0.1, **kwargs: Any) -> None:
        self._reset_noise_scale = reset_noise_scale
        space = Box(low=-np.inf, high=np.inf, shape=(4,), dtype=np.float64)
        MujocoEnv.__init__(self, str(_XML), 5, observation_space=space, **kwargs)

    def _get_obs(self) -> np.ndarray[Any, Any]:
        return np.concatenate([self.data.qpos, self.data.qvel]).ravel()

    def step(self, action: np.ndarray[Any, Any]) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.do_simulation(action, self.frame_skip)
        obs = self._get_obs()
        tip = np.array([obs[0] - POLE_LENGTH * np.sin(obs[1]), -POLE_LENGTH * np.cos(obs[1])])
        reward = float(np.exp(-np.sum((tip - [0.0, POLE_LENGTH]) ** 2) / POLE_LENGTH**2))
        reward -= 0.01 * float(np.sum(np.square(action)))
        return obs, reward, False, False, {}

    def reset_model(self) -> np.ndarray[Any, Any]:
        s = self._reset_noise_scale
        qpos = self.init_qpos + self.np_random.normal(0.0, s, self.model.nq)
        qvel = self.init_qvel + self.np_random.normal(0.0, s, self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()


def register() -> None:
    """Register ``caldec/CartpoleSwingup-v0`` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=CartpoleSwingupEnv, max_episode_steps=200)
