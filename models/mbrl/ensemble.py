"""A probabilistic ensemble (PE) of Gaussian MLPs with batched member weights (PETS).

Each member maps a normalised ``(obs, act)`` to the mean and log-variance of the state delta
``next_obs - obs`` (docs/paper-notes.md, section 5, [paper, code]). Member weights are stacked
as ``(E, in, out)`` so that every layer of every member is one batched matmul. The log-variance
is softly bounded by learned ``max_logvar`` and ``min_logvar`` (Chua et al., 2018, appendix A.1):
``logvar = max - softplus(max - raw)``, then ``logvar = min + softplus(logvar - min)``.
Activations are swish; initial weights are truncated normals with std ``1 / (2 sqrt(in))``
and initial bounds 0.5 and -10, as in the PETS code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class EnsembleConfig:
    obs_dim: int
    act_dim: int
    ensemble_size: int = 5
    hidden: int = 200
    layers: int = 3  # hidden layers
    seed: int = 0


class GaussianEnsemble(nn.Module):
    """``forward(x (E, N, in)) -> (mean, logvar)``, each ``(E, N, obs_dim)``, on deltas."""

    input_mean: torch.Tensor
    input_std: torch.Tensor

    def __init__(self, config: EnsembleConfig) -> None:
        super().__init__()
        if min(config.obs_dim, config.act_dim, config.ensemble_size, config.hidden) < 1:
            raise ModelInputError("obs_dim, act_dim, ensemble_size and hidden must be >= 1")
        if config.layers < 1:
            raise ModelInputError("layers must be >= 1")
        self.config = config
        e, d_in = config.ensemble_size, config.obs_dim + config.act_dim
        sizes = [d_in] + [config.hidden] * config.layers + [2 * config.obs_dim]
        gen = torch.Generator().manual_seed(config.seed)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            w = torch.empty(e, fan_in, fan_out)
            std = 1.0 / (2.0 * float(np.sqrt(fan_in)))
            nn.init.trunc_normal_(w, std=std, a=-2.0 * std, b=2.0 * std, generator=gen)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(e, 1, fan_out)))
        self.max_logvar = nn.Parameter(torch.full((1, 1, config.obs_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, 1, config.obs_dim), -10.0))
        self.register_buffer("input_mean", torch.zeros(d_in))
        self.register_buffer("input_std", torch.ones(d_in))

    @property
    def device(self) -> torch.device:
        return self.input_mean.device

    @property
    def ensemble_size(self) -> int:
        return self.config.ensemble_size

    def fit_normalizer(self, inputs: FloatArray) -> None:
        """Set the input normaliser to the mean and std of ``inputs`` (n, obs_dim + act_dim)."""
        x = np.asarray(inputs, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.input_mean.shape[0] or x.shape[0] < 1:
            raise ModelInputError(f"inputs must be (n >= 1, {self.input_mean.shape[0]})")
        std = x.std(axis=0)
        std[std < 1e-12] = 1.0
        device = self.device
        self.input_mean.copy_(torch.as_tensor(x.mean(axis=0), dtype=torch.float32, device=device))
        self.input_std.copy_(torch.as_tensor(std, dtype=torch.float32, device=device))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = (x - self.input_mean) / self.input_std
        n_layers = len(self.weights)
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if k < n_layers - 1:
                h = F.silu(h)
        mean, raw = h.chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def weight_decay(self) -> torch.Tensor:
        """PETS's L2 penalty, growing with depth: 2.5e-5 for the first layer to 1e-4 [code]."""
        decays = np.linspace(2.5e-5, 1e-4, len(self.weights))
        terms = [float(c) * 0.5 * (w**2).sum() for c, w in zip(decays, self.weights, strict=True)]
        return torch.stack(terms).sum()
