"""The PETS agent: CEM over action sequences, scored by particle rollouts of the model.

The objective for candidates ``(pop, H, A)`` runs ``particles`` rollouts per candidate through
``Dynamics.sample_next`` and returns the mean return; a particle that reaches a terminal state
earns nothing afterwards, and a non-finite return counts as ``-1e6`` (PETS treats NaN costs as
very high). The optimiser is ``models.planning.cem`` with PETS's bounded variance, alpha 0.1 and
a warm start: the last solution shifted by one step (Chua et al., 2018).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from caldec.models.errors import ModelInputError
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.planning import cem
from caldec.models.types import FloatArray

RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
TerminationFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class MPCConfig:
    horizon: int = 25
    population: int = 400
    elites: int = 40
    iterations: int = 5
    particles: int = 20
    alpha: float = 0.1


class MPCAgent:
    """``act(obs) -> action``: replan every step, execute the first action (MPC)."""

    def __init__(
        self,
        dynamics: Dynamics,
        reward_fn: RewardFn,
        termination_fn: TerminationFn,
        low: FloatArray,
        high: FloatArray,
        config: MPCConfig,
        rng: np.random.Generator,
        generator: torch.Generator,
    ) -> None:
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape or np.any(self.high < self.low):
            raise ModelInputError("action bounds must have one shape with high >= low")
        if config.particles < 1 or config.horizon < 1:
            raise ModelInputError("need particles >= 1 and horizon >= 1")
        if dynamics.propagation == "ts" and config.particles % dynamics.model.ensemble_size:
            raise ModelInputError("TS needs particles divisible by the ensemble size")
        self.dynamics = dynamics
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.config = config
        self.rng = rng
        self.generator = generator
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (call at the start of an episode)."""
        mid = (self.low + self.high) / 2.0
        self._mean = np.tile(mid, (self.config.horizon, 1))

    @torch.no_grad()
    def rollout_returns(self, obs: FloatArray, candidates: FloatArray) -> FloatArray:
        """Mean particle return of each candidate sequence ``(pop, H, A)`` from ``obs``."""
        pop, horizon, _ = candidates.shape
        p, device = self.config.particles, self.dynamics.device
        state = torch.as_tensor(obs, dtype=torch.float32, device=device).repeat(pop * p, 1)
        acts = torch.as_tensor(candidates, dtype=torch.float32, device=device)
        acts = acts.repeat_interleave(p, dim=0)  # row c * p + k is particle k of candidate c
        total = torch.zeros(pop * p, device=device)
        alive = torch.ones(pop * p, dtype=torch.bool, device=device)
        for t in range(horizon):
            a = acts[:, t]
            nxt = self.dynamics.sample_next(state, a, self.generator)
            total += torch.where(alive, self.reward_fn(state, a, nxt), 0.0)
            alive &= ~self.termination_fn(nxt)
            state = nxt
        returns = total.reshape(pop, p).mean(dim=1).double().cpu().numpy()
        return np.where(np.isfinite(returns), returns, -1e6)

    def act(self, obs: FloatArray) -> FloatArray:
        """Plan from ``obs`` and return the first action of the CEM solution."""
        o = np.asarray(obs, dtype=np.float64).reshape(-1)
        c = self.config
        result = cem(
            lambda cand: self.rollout_returns(o, cand),
            self.low,
            self.high,
            c.horizon,
            self.rng,
            population=c.population,
            elites=c.elites,
            iterations=c.iterations,
            alpha=c.alpha,
            integer=False,
            action_shape=(self.low.size,),
            init_mean=self._mean,
            bounded_variance=True,
        )
        solution = result.mean if result.mean is not None else result.best
        self._mean = np.concatenate([solution[1:], ((self.low + self.high) / 2.0)[None]])
        return np.asarray(solution[0], dtype=np.float64)
