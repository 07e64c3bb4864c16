"""One-step predictive distributions of the ensemble, and sampling them (PETS propagation).

- DS, distribution sampling [paper, code]: every input goes through all members; the members'
  Gaussians are moment-matched into one, ``mu = mean_e mu_e`` and
  ``var = mean_e var_e + var_e(mu_e)``, and the next state is sampled from it.
- TS, trajectory sampling (TS-infinity): row ``n`` always goes through member ``n % E``, so a
  particle keeps its member along the whole horizon, and samples from that member's Gaussian.

With a ``DimensionwiseRecalibrator`` the standard normal draw is replaced by the recalibrated
one, ``Phi^-1(R_d^-1(u))``: this is calibrated PETS (paper section 6.2.2).
"""

from __future__ import annotations

from typing import Literal

import torch

from caldec.models.errors import ModelInputError
from caldec.models.mbrl.ensemble import GaussianEnsemble
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator

Propagation = Literal["ds", "ts"]


class Dynamics:
    """The ensemble as a stochastic dynamics model ``sample_next(obs, act) -> next_obs``."""

    def __init__(
        self,
        model: GaussianEnsemble,
        propagation: Propagation = "ds",
        recalibrator: DimensionwiseRecalibrator | None = None,
    ) -> None:
        if propagation not in ("ds", "ts"):
            raise ModelInputError(f"unknown propagation {propagation!r}; use 'ds' or 'ts'")
        self.model = model
        self.propagation = propagation
        self.recalibrator = recalibrator

    @property
    def device(self) -> torch.device:
        return self.model.device

    def member_moments(
        self, obs: torch.Tensor, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's delta mean and variance for every row: ``(E, N, D)`` each."""
        x = torch.cat([obs, act], dim=-1)
        mean, logvar = self.model(x.unsqueeze(0).expand(self.model.ensemble_size, -1, -1))
        return mean, logvar.exp()

    def predictive(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussians that propagation samples, on deltas: ``(K, N, D)`` means, variances.

        ``K = 1`` for DS (the moment-matched Gaussian) and ``K = E`` for TS (each member's).
        """
        mean, var = self.member_moments(obs, act)
        if self.propagation == "ts":
            return mean, var
        mu = mean.mean(dim=0)
        total = var.mean(dim=0) + ((mean - mu) ** 2).mean(dim=0)  # faster than Tensor.var
        return mu.unsqueeze(0), total.unsqueeze(0)

    def _moments_for_rows(
        self, obs: torch.Tensor, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.propagation == "ds":
            mu, var = self.predictive(obs, act)
            return mu[0], var[0]
        e, n = self.model.ensemble_size, obs.shape[0]
        if n % e:
            raise ModelInputError(f"TS needs a row count divisible by the ensemble size {e}")
        x = torch.cat([obs, act], dim=-1)
        grouped = x.reshape(n // e, e, -1).transpose(0, 1)  # row n -> member n % e
        mean, logvar = self.model(grouped)
        d = mean.shape[-1]
        return (
            mean.transpose(0, 1).reshape(n, d),
            logvar.exp().transpose(0, 1).reshape(n, d),
        )

    def standard_draws(self, shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        """Standard normals, or their recalibrated version when a recalibrator is set."""
        if self.recalibrator is None:
            return torch.randn(shape, generator=generator, device=self.device)
        return self.recalibrator.sample(shape, generator)

    @torch.no_grad()
    def sample_next(
        self, obs: torch.Tensor, act: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """Sample ``next_obs = obs + delta`` for every row."""
        mean, var = self._moments_for_rows(obs, act)
        z = self.standard_draws(mean.shape, generator)
        return obs + mean + var.sqrt() * z

    @torch.no_grad()
    def mean_next(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The predictive mean of ``next_obs`` (the ensemble average; used for k-step error)."""
        mean, _ = self.member_moments(obs, act)
        return obs + mean.mean(dim=0)
