"""The demand model: a Bayesian DenseNet with MC (variational) dropout, recalibrated per day ahead.

Paper section 6.2.1: five dense layers of 128 units, dropout 0.5, PReLU; it predicts sales on
each of the next 5 days; the mean and variance of the dropout samples give a Gaussian per day
ahead, which is recalibrated (isotonic, per day ahead) on held-out calibration days.
[ours] "Dense" connections as in DenseNet: each layer sees the input and every earlier layer's
output. Trained on squared error with Adam; 50 dropout samples per forecast by default.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from caldec.models.calibration.metrics import calibration_error, gaussian_pit
from caldec.models.calibration.recalibrators import IsotonicRecalibrator, recalibrator_from_state
from caldec.models.errors import ModelInputError, NotFittedError
from caldec.models.types import FloatArray

_PREDICT_LOCK = threading.Lock()


@dataclass(frozen=True)
class DemandModelConfig:
    n_features: int
    horizon: int = 5
    width: int = 128
    depth: int = 5
    dropout: float = 0.5
    epochs: int = 20
    batch_size: int = 256
    learning_rate: float = 1e-3
    mc_samples: int = 50
    seed: int = 0


class DenseNet(nn.Module):
    """Dense layers with PReLU and dropout; every layer takes all earlier activations."""

    def __init__(self, config: DemandModelConfig) -> None:
        super().__init__()
        width, inputs = config.width, config.n_features
        self.blocks = nn.ModuleList()
        for k in range(config.depth):
            self.blocks.append(
                nn.Sequential(
                    nn.Linear(inputs + k * width, width), nn.PReLU(), nn.Dropout(config.dropout)
                )
            )
        self.head = nn.Linear(inputs + config.depth * width, config.horizon)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = [x]
        for block in self.blocks:
            features.append(block(torch.cat(features, dim=-1)))
        out: torch.Tensor = self.head(torch.cat(features, dim=-1))
        return out


class DemandModel:
    """Fit on ``(n, F)`` features and ``(n, H)`` targets; forecast Gaussians by MC dropout."""

    def __init__(self, config: DemandModelConfig) -> None:
        self.config = config
        self.recalibrators_: list[IsotonicRecalibrator | None] = [None] * config.horizon
        # [ours] per day ahead, what the MC-dropout std is multiplied by before recalibration
        self.variance_scale_: FloatArray = np.ones(config.horizon)

    def fit(
        self, x: FloatArray, y: FloatArray, progress: Callable[[int, float], None] | None = None
    ) -> DemandModel:
        """Train the network; ``progress(epoch, loss)`` is called after each epoch."""
        if x.ndim != 2 or x.shape[1] != self.config.n_features:
            raise ModelInputError(f"x must be (n, {self.config.n_features})")
        if y.shape != (x.shape[0], self.config.horizon) or not np.all(np.isfinite(y)):
            raise ModelInputError(f"y must be finite and (n, {self.config.horizon})")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed)
            net = DenseNet(self.config)
            optimiser = torch.optim.Adam(net.parameters(), lr=self.config.learning_rate)
            xt = torch.as_tensor(x, dtype=torch.float32)
            yt = torch.as_tensor(y, dtype=torch.float32)
            net.train()
            for epoch in range(self.config.epochs):
                order = torch.randperm(xt.shape[0])
                total = 0.0
                for start in range(0, xt.shape[0], self.config.batch_size):
                    idx = order[start : start + self.config.batch_size]
                    optimiser.zero_grad()
                    loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
                    loss.backward()  # type: ignore[no-untyped-call]
                    optimiser.step()
                    total += float(loss.detach()) * idx.numel()
                if progress is not None:
                    progress(epoch, total / xt.shape[0])
        self.net_ = net
        return self

    def _net(self) -> DenseNet:
        if not hasattr(self, "net_"):
            raise NotFittedError("DemandModel is not fitted")
        return self.net_

    def predict(self, x: FloatArray, seed: int = 0) -> tuple[FloatArray, FloatArray]:
        """MC-dropout Gaussian per day ahead: ``(mean, std)``, each ``(n, H)``."""
        net = self._net()
        net.train()  # dropout stays on: each pass is a sample of the approximate posterior
        # [ours] the seed is torch's global generator's: two requests at once must not interleave
        with _PREDICT_LOCK, torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.manual_seed(seed)
            xt = torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=torch.float32)
            # one forward pass over every (sample, row): each copy draws its own dropout masks
            draws = net(xt.repeat(self.config.mc_samples, 1)).reshape(
                self.config.mc_samples, xt.shape[0], -1
            )
        mean = draws.mean(dim=0).double().numpy()
        std = draws.std(dim=0).double().numpy()
        return mean, np.maximum(std, 1e-6)

    def fit_recalibration(self, mean: FloatArray, std: FloatArray, y: FloatArray) -> DemandModel:
        """One isotonic recalibrator per day ahead, on held-out calibration forecasts, after a
        variance scale.

        [ours] MC dropout's spread can be far too narrow (about 17 times on the synthetic
        Favorita files): most held-out PIT values are then 0 or 1 to within 1e-6, an isotonic
        map of them cannot widen the forecast past the sampler's clip (4.75 sigma), and the
        recalibrated upper tail stays short. So each day ahead's std is first multiplied by
        ``sqrt(mean(z^2))`` on the calibration set (the scale's maximum likelihood with the mean
        fixed), and the paper's isotonic recalibrator is fit on the PITs of that Gaussian."""
        z = (y - mean) / np.maximum(std, 1e-12)
        # a few points at the std's floor must not blow the scale up: |z| is clipped at 50
        # robust sigmas (median |z| / 0.6745) first
        robust = np.median(np.abs(z), axis=0) / 0.6745
        z = np.clip(z, -50 * robust, 50 * robust)
        self.variance_scale_ = np.clip(np.sqrt(np.mean(z * z, axis=0)), 1e-3, 1e6)
        scaled = std * self.variance_scale_[None, :]
        self.recalibrators_ = [
            IsotonicRecalibrator().fit(gaussian_pit(mean[:, h], scaled[:, h], y[:, h]))
            for h in range(self.config.horizon)
        ]
        return self

    def calibration_errors(
        self, mean: FloatArray, std: FloatArray, y: FloatArray
    ) -> dict[str, list[float]]:
        """Eq. 2 per day ahead, raw and after the variance scale and the recalibrators."""
        raw, recal = [], []
        for h in range(self.config.horizon):
            raw.append(calibration_error(gaussian_pit(mean[:, h], std[:, h], y[:, h])))
            r = self.recalibrators_[h]
            scaled = gaussian_pit(mean[:, h], std[:, h] * self.variance_scale_[h], y[:, h])
            recal.append(calibration_error(r.transform(scaled)) if r is not None else raw[-1])
        return {"raw": raw, "recalibrated": recal}

    def to_state(self) -> dict[str, Any]:
        weights = {
            k.replace(".", "__"): v.detach().numpy().copy()
            for k, v in self._net().state_dict().items()
        }
        recal = {str(h): r.to_state() for h, r in enumerate(self.recalibrators_) if r is not None}
        return {"weights": weights, "recalibrators": recal, "variance_scale": self.variance_scale_}

    @classmethod
    def from_state(cls, config: DemandModelConfig, state: dict[str, Any]) -> DemandModel:
        model = cls(config)
        net = DenseNet(config)
        net.load_state_dict(
            {
                k.replace("__", "."): torch.as_tensor(np.asarray(v))
                for k, v in state["weights"].items()
            }
        )
        model.net_ = net
        if "variance_scale" in state:  # artifacts made before it was fit have none: 1
            model.variance_scale_ = np.asarray(state["variance_scale"], dtype=np.float64)
        for key, value in dict(state.get("recalibrators", {})).items():
            recal = recalibrator_from_state(value)
            if isinstance(recal, IsotonicRecalibrator):
                model.recalibrators_[int(key)] = recal
        return model
