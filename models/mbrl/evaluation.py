"""Diagnostics of a dynamics model on held-out transitions (docs/paper-notes.md, section 1).

- ``calibration_report``: Gaussian NLL of the predictive distribution (nats per dimension),
  calibration error (eq. 2, 20 thresholds, averaged over dimensions) of the raw forecast and of
  the recalibrated one, the reliability curve (averaged over dimensions) for both, and sharpness
  (mean predictive variance). Under TS every member's Gaussian is a forecast, so PITs pool them.
- ``k_step_error``: RMSE of the ensemble-mean prediction after ``k`` steps of the logged actions,
  started at every step with ``k`` steps left in its episode.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from caldec.models.calibration.metrics import calibration_error, gaussian_pit, reliability_curve
from caldec.models.errors import ModelInputError
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.transitions import Transitions
from caldec.models.types import FloatArray


@torch.no_grad()
def predictive_numpy(
    dynamics: Dynamics, obs: FloatArray, act: FloatArray, batch: int = 4096
) -> tuple[FloatArray, FloatArray]:
    """Predictive means and stds of ``next_obs``, ``(K, N, D)`` each (see ``Dynamics``)."""
    means, stds = [], []
    for start in range(0, obs.shape[0], batch):
        o = torch.as_tensor(obs[start : start + batch], dtype=torch.float32, device=dynamics.device)
        a = torch.as_tensor(act[start : start + batch], dtype=torch.float32, device=dynamics.device)
        mu, var = dynamics.predictive(o, a)
        means.append((o.unsqueeze(0) + mu).double().cpu().numpy())
        stds.append(var.sqrt().double().cpu().numpy())
    return np.concatenate(means, axis=1), np.concatenate(stds, axis=1)


def transition_pits(dynamics: Dynamics, data: Transitions) -> FloatArray:
    """Raw PITs of every observed ``next_obs`` dimension, ``(K * N, D)``."""
    mean, std = predictive_numpy(dynamics, data.obs, data.act)
    y = np.broadcast_to(data.next_obs, mean.shape)
    d = data.obs_dim
    return gaussian_pit(mean, std, y).reshape(-1, d)


def gaussian_nll(mean: FloatArray, std: FloatArray, y: FloatArray) -> float:
    """Mean Gaussian negative log-likelihood per dimension, in nats."""
    var = np.maximum(std, 1e-12) ** 2
    return float(np.mean(0.5 * (np.log(2 * np.pi * var) + (y - mean) ** 2 / var)))


def _mean_over_dims(pit: FloatArray, fn: Any) -> Any:
    return np.mean([fn(pit[:, d]) for d in range(pit.shape[1])], axis=0)


def calibration_report(
    dynamics: Dynamics, recalibrator: DimensionwiseRecalibrator | None, data: Transitions
) -> dict[str, Any]:
    """NLL, eq. 2 before and after recalibration, reliability curves and sharpness on ``data``."""
    if len(data) < 1:
        raise ModelInputError("calibration_report needs at least one transition")
    mean, std = predictive_numpy(dynamics, data.obs, data.act)
    y = np.broadcast_to(data.next_obs, mean.shape)
    raw = gaussian_pit(mean, std, y).reshape(-1, data.obs_dim)
    report: dict[str, Any] = {
        "n": len(data),
        "nll": gaussian_nll(mean, std, y),
        "sharpness": float(np.mean(std**2)),
        "cal_error_raw": float(_mean_over_dims(raw, calibration_error)),
        "cal_error_per_dim_raw": [float(calibration_error(raw[:, d])) for d in range(raw.shape[1])],
        "reliability_raw": _mean_over_dims(raw, lambda p: reliability_curve(p)[1]).tolist(),
    }
    if recalibrator is not None:
        recal = recalibrator.transform(raw)
        report["cal_error_recal"] = float(_mean_over_dims(recal, calibration_error))
        report["cal_error_per_dim_recal"] = [
            float(calibration_error(recal[:, d])) for d in range(recal.shape[1])
        ]
        report["reliability_recal"] = _mean_over_dims(
            recal, lambda p: reliability_curve(p)[1]
        ).tolist()
    return report


@torch.no_grad()
def k_step_error(
    dynamics: Dynamics, data: Transitions, ks: tuple[int, ...] = (1, 5, 10)
) -> dict[str, float]:
    """RMSE of the mean prediction ``k`` steps ahead, per ``k`` (NaN when no episode is long)."""
    out: dict[str, float] = {}
    episodes = data.episodes()
    for k in ks:
        if k < 1:
            raise ModelInputError("k must be >= 1")
        errors = []
        for ep in episodes:
            n = len(ep)
            if n < k:
                continue
            starts = np.arange(n - k + 1)
            state = torch.as_tensor(ep.obs[starts], dtype=torch.float32, device=dynamics.device)
            for j in range(k):
                a = torch.as_tensor(ep.act[starts + j], dtype=torch.float32, device=dynamics.device)
                state = dynamics.mean_next(state, a)
            errors.append((state.double().cpu().numpy() - ep.next_obs[starts + k - 1]) ** 2)
        out[str(k)] = float(np.sqrt(np.mean(np.concatenate(errors)))) if errors else float("nan")
    return out
