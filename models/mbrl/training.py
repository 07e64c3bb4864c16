"""Training the probabilistic ensemble as the PETS code does (docs/paper-notes.md, section 5).

Each member sees its own bootstrap resample of the training set, reshuffled every epoch. The
loss per member is the Gaussian NLL on state deltas, ``mean((mu - y)^2 exp(-logvar) + logvar)``,
summed over members, plus ``0.01 (sum max_logvar - sum min_logvar)`` and the L2 penalty; Adam,
learning rate 1e-3, batch 32, 5 epochs per trial [code]. The optimiser lives on between trials,
so each trial continues from the last one's weights, as in the PETS code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from caldec.models.errors import ModelInputError
from caldec.models.mbrl.ensemble import GaussianEnsemble
from caldec.models.types import FloatArray


@dataclass(frozen=True)
class TrainingConfig:
    learning_rate: float = 1e-3
    batch_size: int = 32
    epochs: int = 5
    logvar_bound_weight: float = 0.01


def model_inputs(obs: FloatArray, act: FloatArray) -> FloatArray:
    """The ensemble's input rows, ``[obs, act]``."""
    return np.concatenate([np.asarray(obs, np.float64), np.asarray(act, np.float64)], axis=1)


class EnsembleTrainer:
    """Holds the ensemble and its Adam optimiser; ``train`` runs epochs on a dataset."""

    def __init__(self, model: GaussianEnsemble, config: TrainingConfig) -> None:
        self.model = model
        self.config = config
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)

    def _loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        mean, logvar = self.model(x)
        nll = ((mean - y) ** 2 * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        bounds = self.model.max_logvar.sum() - self.model.min_logvar.sum()
        loss: torch.Tensor = nll + self.config.logvar_bound_weight * bounds
        return loss + self.model.weight_decay()

    def train(
        self, inputs: FloatArray, targets: FloatArray, rng: np.random.Generator
    ) -> list[float]:
        """Fit the normaliser, then train ``epochs`` epochs; returns the mean loss per epoch."""
        x = np.asarray(inputs, dtype=np.float64)
        y = np.asarray(targets, dtype=np.float64)
        if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 1:
            raise ModelInputError("inputs and targets must be 2-d with the same rows (>= 1)")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ModelInputError("inputs and targets must be finite")
        self.model.fit_normalizer(x)
        device = self.model.device
        xt = torch.as_tensor(x, dtype=torch.float32, device=device)
        yt = torch.as_tensor(y, dtype=torch.float32, device=device)
        n, e, batch = x.shape[0], self.model.ensemble_size, self.config.batch_size
        boot = rng.integers(0, n, size=(e, n))
        losses: list[float] = []
        self.model.train()
        for _ in range(self.config.epochs):
            order = rng.permuted(boot, axis=1)
            total, batches = 0.0, 0
            for start in range(0, n, batch):
                idx = torch.as_tensor(order[:, start : start + batch], device=device)
                loss = self._loss(xt[idx], yt[idx])
                self.optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                self.optimizer.step()
                total += float(loss.detach())
                batches += 1
            losses.append(total / batches)
        self.model.eval()
        return losses

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
