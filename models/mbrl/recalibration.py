"""Per-dimension recalibration of predictive Gaussians, sampled by inverse CDF
(docs/paper-notes.md, sections 1 and 5).

On held-out transitions, PITs ``p = Phi((y - mu) / sigma)`` are computed per output dimension
and one recalibrator ``R_d`` is fit per dimension (isotonic by default, the authors'
sigmoid-on-p as an option; ``models.calibration.recalibrators``). Sampling the recalibrated
forecaster is
``y = mu + sigma * Phi^-1(R_d^-1(u))``, ``u ~ U(0, 1)`` [paper]. For speed inside rollouts the
map ``u -> Phi^-1(R_d^-1(u))`` is tabulated at the ``grid_size`` levels ``(i + 0.5) / G``, and a
sample is a uniform pick of one level, so one random integer and one gather per number
[ours: G = 8192, R_d^-1 clipped to ``[1e-6, 1 - 1e-6]``; a calibrated model's draws then reach
3.8 sigma].
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from scipy.stats import norm

from caldec.models.calibration.recalibrators import (
    Recalibrator,
    RecalibratorKind,
    make_recalibrator,
    recalibrator_from_state,
)
from caldec.models.errors import ModelInputError, check_fitted
from caldec.models.types import FloatArray


class DimensionwiseRecalibrator:
    """One recalibrator per output dimension; ``fit(pit (n, D))`` returns ``self``.

    >>> from caldec.models.calibration.metrics import gaussian_pit
    >>> rng = np.random.default_rng(0)
    >>> pit = gaussian_pit(np.zeros((500, 2)), np.full((500, 2), 0.5), rng.normal(size=(500, 2)))
    >>> r = DimensionwiseRecalibrator().fit(pit)   # forecasts twice too sharp
    >>> z = r.sample(torch.Size([20000, 2]), torch.Generator().manual_seed(0))
    >>> [round(float(s), 1) for s in z.std(dim=0)]   # samples widen by about 2x
    [1.9, 1.9]
    """

    def __init__(
        self,
        kind: RecalibratorKind = "isotonic",
        grid_size: int = 8192,
        clip: float = 1e-6,
        seed: int = 0,
    ) -> None:
        self.kind = kind
        self.grid_size = grid_size
        self.clip = clip
        self.seed = seed
        self._table_cache: dict[str, torch.Tensor] = {}

    def fit(self, pit: ArrayLike) -> DimensionwiseRecalibrator:
        p = np.asarray(pit, dtype=np.float64)
        if p.ndim != 2 or p.shape[0] < 2:
            raise ModelInputError("pit must be (n >= 2, D)")
        self.recalibrators_: list[Recalibrator] = [
            make_recalibrator(self.kind, seed=self.seed + d).fit(p[:, d]) for d in range(p.shape[1])
        ]
        self._build_table()
        return self

    def _build_table(self) -> None:
        levels = (np.arange(self.grid_size) + 0.5) / self.grid_size
        rows = [
            norm.ppf(np.clip(r.inverse(levels), self.clip, 1.0 - self.clip))
            for r in self.recalibrators_
        ]
        self.z_table_ = np.asarray(rows, dtype=np.float64).T  # (G, D)
        self._table_cache = {}

    def _check_fitted(self) -> None:
        check_fitted(self, "recalibrators_")

    @property
    def n_dims(self) -> int:
        self._check_fitted()
        return len(self.recalibrators_)

    def transform(self, pit: ArrayLike) -> FloatArray:
        """Recalibrated PITs ``R_d(p)`` per column."""
        self._check_fitted()
        p = np.asarray(pit, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != self.n_dims:
            raise ModelInputError(f"pit must be (n, {self.n_dims})")
        return np.stack([r.transform(p[:, d]) for d, r in enumerate(self.recalibrators_)], axis=1)

    def _table(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = f"{device}:{dtype}"
        table = self._table_cache.get(key)
        if table is None:
            table = torch.as_tensor(self.z_table_, dtype=dtype, device=device)
            self._table_cache[key] = table
        return table

    def standard_normal(self, u: torch.Tensor) -> torch.Tensor:
        """``Phi^-1(R_d^-1(u))`` for uniforms ``u (N, D)``, read off the quantile table."""
        self._check_fitted()
        idx = (u * self.grid_size).long().clamp(0, self.grid_size - 1)
        return torch.gather(self._table(u.device, u.dtype), 0, idx)

    def sample(
        self, shape: torch.Size, generator: torch.Generator, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """Recalibrated standard normals of ``shape (N, D)``: uniform picks of the table rows."""
        self._check_fitted()
        device = generator.device
        idx = torch.randint(0, self.grid_size, tuple(shape), generator=generator, device=device)
        return torch.gather(self._table(device, dtype), 0, idx)

    def to_state(self) -> dict[str, Any]:
        self._check_fitted()
        return {
            "kind": self.kind,
            "grid_size": self.grid_size,
            "clip": self.clip,
            "seed": self.seed,
            "dims": {str(d): r.to_state() for d, r in enumerate(self.recalibrators_)},
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> DimensionwiseRecalibrator:
        r = cls(state["kind"], int(state["grid_size"]), float(state["clip"]), int(state["seed"]))
        dims = state["dims"]
        r.recalibrators_ = [recalibrator_from_state(dims[str(d)]) for d in range(len(dims))]
        r._build_table()
        return r
