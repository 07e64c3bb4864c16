"""One PETS run's parameters; defaults come from the task's settings (models.mbrl.tasks)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from caldec.models.calibration.recalibrators import RECALIBRATOR_KINDS
from caldec.models.errors import ModelInputError
from caldec.models.mbrl.tasks import get_task

# fields renamed since checkpoints were written (old name -> new), read under the new name
RENAMED = {"cal_fraction": "calibration_fraction"}
# the calibrated agent's recalibrator unless told otherwise (docs/mbrl/README.md, "Which
# recalibrator": chosen by held-out calibration, not by return)
DEFAULT_RECALIBRATOR = "sigmoid-logit"


@dataclass(frozen=True)
class RunConfig:
    env: str
    calibrate: bool
    seed: int
    trials: int
    steps_per_trial: int
    horizon: int
    population: int
    elites: int
    iterations: int
    particles: int
    hidden: int
    layers: int
    epochs: int
    ensemble_size: int = 5
    propagation: str = "ds"
    recalibrator: str = DEFAULT_RECALIBRATOR
    calibration_fraction: float = 0.2  # Algorithm 1's held-out share, re-split every trial [code]
    batch_size: int = 32
    learning_rate: float = 1e-3
    device: str = "cpu"
    threads: int = 0  # torch threads; 0 leaves torch's default

    @property
    def run_id(self) -> str:
        return f"{self.env}-{self.variant}-s{self.seed}"

    @property
    def legacy_run_id(self) -> str | None:
        """Where a calibrated isotonic run lived before runs were named by recalibrator."""
        if self.calibrate and self.recalibrator == "isotonic":
            return f"{self.env}-calibrated-s{self.seed}"
        return None

    @property
    def variant(self) -> str:
        """The agent: ``calibrated-<recalibrator>`` or ``uncalibrated`` (which fits the
        recalibrator only to report what it would have done)."""
        return f"calibrated-{self.recalibrator}" if self.calibrate else "uncalibrated"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def same_run(self, other: dict[str, Any]) -> bool:
        """Whether a checkpoint's config describes this run (``trials`` and ``device`` aside)."""
        mine = self.to_dict()
        skip = {"trials", "device", "threads"}
        other = {RENAMED.get(k, k): v for k, v in other.items()}
        return all(other.get(k) == v for k, v in mine.items() if k not in skip)


def make_config(env: str, calibrate: bool, seed: int, **overrides: Any) -> RunConfig:
    """A ``RunConfig`` with the task's settings, overridden by the non-``None`` ``overrides``."""
    defaults = asdict(get_task(env).settings)
    defaults.pop("source")
    base = RunConfig(env=env, calibrate=calibrate, seed=seed, **defaults)
    names = {f.name for f in fields(RunConfig)}
    unknown = set(overrides) - names
    if unknown:
        raise ModelInputError(f"unknown run parameters: {', '.join(sorted(unknown))}")
    config = replace(base, **{k: v for k, v in overrides.items() if v is not None})
    if config.trials < 1 or config.steps_per_trial < 1:
        raise ModelInputError("need trials >= 1 and steps_per_trial >= 1")
    if config.propagation not in ("ds", "ts"):
        raise ModelInputError("propagation must be 'ds' or 'ts'")
    if config.recalibrator not in RECALIBRATOR_KINDS:
        raise ModelInputError(f"recalibrator must be one of {', '.join(RECALIBRATOR_KINDS)}")
    if not 0.0 < config.calibration_fraction < 1.0:
        raise ModelInputError("calibration_fraction must lie in (0, 1)")
    return config
