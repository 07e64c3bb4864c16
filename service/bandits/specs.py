"""Build the pure model objects from a stored policy's configuration."""

from __future__ import annotations

from typing import Any

from models.callinucb import CalLinUCB, CalLinUCBConfig
from models.linucb import LinUCB, LinUCBConfig

LINUCB_FIELDS = ("alpha", "ridge", "estimate_noise", "refactor_every")
CALLINUCB_FIELDS = (
    *LINUCB_FIELDS,
    "recalibrator",
    "per_arm",
    "min_calibration_points",
    "quantile_clip",
    "seed",
)


def new_model(algorithm: str, n_arms: int, n_features: int, params: dict[str, Any]) -> LinUCB:
    """A fresh policy model for ``algorithm`` with the stored ``params``."""
    if algorithm == "callinucb":
        cal = CalLinUCBConfig(
            n_arms=n_arms, n_features=n_features, **{k: params[k] for k in CALLINUCB_FIELDS}
        )
        return CalLinUCB(cal)
    if algorithm == "linucb":
        lin = LinUCBConfig(
            n_arms=n_arms, n_features=n_features, **{k: params[k] for k in LINUCB_FIELDS}
        )
        return LinUCB(lin)
    raise ValueError(f"unknown algorithm {algorithm!r}")
