"""Build the pure model objects from a stored policy's configuration."""

from __future__ import annotations

from typing import Any

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig

LINUCB_FIELDS = ("alpha", "ridge", "estimate_noise", "refactor_every")
CALLINUCB_FIELDS = (
    *LINUCB_FIELDS,
    "recalibrator",
    "binary_recalibrator",
    "reward_type",
    "score",
    "per_arm",
    "min_calibration_points",
    "quantile_clip",
    "seed",
)


# [ours] What a policy stored before these parameters existed is read with (migration 0005
# writes them into its stored parameters as well).
CALLINUCB_DEFAULTS: dict[str, Any] = {
    "alpha": 1.0,
    "ridge": 1.0,
    "estimate_noise": False,
    "refactor_every": 256,
    "recalibrator": "isotonic",
    "binary_recalibrator": "platt",
    "reward_type": "continuous",
    "score": "quantile",
    "per_arm": False,
    "min_calibration_points": 30,
    "quantile_clip": 1e-4,
    "seed": 0,
}


def new_model(algorithm: str, n_arms: int, n_features: int, params: dict[str, Any]) -> LinUCB:
    """A fresh policy model for ``algorithm`` with the stored ``params``."""
    if algorithm == "callinucb":
        cal = CalLinUCBConfig(
            n_arms=n_arms,
            n_features=n_features,
            **{k: params.get(k, CALLINUCB_DEFAULTS[k]) for k in CALLINUCB_FIELDS},
        )
        return CalLinUCB(cal)
    if algorithm == "linucb":
        lin = LinUCBConfig(
            n_arms=n_arms, n_features=n_features, **{k: params[k] for k in LINUCB_FIELDS}
        )
        return LinUCB(lin)
    raise ValueError(f"unknown algorithm {algorithm!r}")
