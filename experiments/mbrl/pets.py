"""The PETS loop with the paper's Algorithm 1, checkpointed after every trial.

Trial 0 acts uniformly at random [code: one random rollout]. Every later trial: split all data
so far into D_train and D_cal afresh (80/20 at random) for both agents; train the ensemble on
D_train (5 epochs, continuing from the last weights); fit the per-dimension recalibrator on
D_cal; act for one episode with MPC, through the recalibrated model (calibrated agent) or the
raw one (uncalibrated agent). The uncalibrated agent fits a recalibrator too, but only to report
what recalibration would change. Before the new episode joins the data, the model is scored on
it: NLL, calibration error before and after recalibration, reliability, sharpness.

A checkpoint (``checkpoint.pt``, written atomically) holds the ensemble and optimiser, the data,
the records, and the numpy and torch generator states, so a resumed run continues exactly as an
uninterrupted one would.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caldec.experiments.mbrl.config import RunConfig
from caldec.experiments.mbrl.episodes import make_env, run_episode, uniform_policy
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.mbrl.ensemble import EnsembleConfig, GaussianEnsemble
from caldec.models.mbrl.evaluation import calibration_report, transition_pits
from caldec.models.mbrl.mpc import MPCAgent, MPCConfig
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.tasks import get_task
from caldec.models.mbrl.training import EnsembleTrainer, TrainingConfig, model_inputs
from caldec.models.mbrl.transitions import Transitions, concatenate, random_split

CHECKPOINT = "checkpoint.pt"
TrialCallback = Callable[[RunConfig, dict[str, Any]], None]

_DATA_KEYS = ("obs", "act", "next_obs", "rew", "done", "episode")


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("caldec")
    except PackageNotFoundError:
        return "unknown"


def _lists(state: Any) -> Any:
    """Numpy arrays to lists, so that ``torch.load(weights_only=True)`` accepts the state."""
    if isinstance(state, dict):
        return {k: _lists(v) for k, v in state.items()}
    if isinstance(state, np.ndarray):
        return state.tolist()
    if isinstance(state, np.generic):
        return state.item()
    return state


class PetsRun:
    """One PETS run (task, variant, seed) that lives in ``run_dir`` and resumes from it."""

    def __init__(self, config: RunConfig, run_dir: Path) -> None:
        self.config = config
        self.run_dir = run_dir
        self.task = get_task(config.env)
        self.device = torch.device(config.device)
        if config.threads > 0:
            torch.set_num_threads(config.threads)
        self.env = make_env(config.env, config.steps_per_trial)
        space = self.env.action_space
        self.low = np.asarray(space.low, dtype=np.float64)  # type: ignore[attr-defined]
        self.high = np.asarray(space.high, dtype=np.float64)  # type: ignore[attr-defined]
        obs_dim = int(np.prod(self.env.observation_space.shape or (1,)))
        self.model = GaussianEnsemble(
            EnsembleConfig(
                obs_dim,
                self.low.size,
                config.ensemble_size,
                config.hidden,
                config.layers,
                seed=config.seed,
            )
        ).to(self.device)
        self.trainer = EnsembleTrainer(
            self.model,
            TrainingConfig(config.learning_rate, config.batch_size, config.epochs),
        )
        self.rng = np.random.default_rng([config.seed, 7])
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed)
        self.data: Transitions | None = None
        self.records: list[dict[str, Any]] = []
        self.recalibrator: DimensionwiseRecalibrator | None = None
        self.wall_seconds = 0.0
        self._load()

    # -- checkpoints -------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT

    def _load(self) -> None:
        if not self.checkpoint_path.exists():
            return
        state = torch.load(self.checkpoint_path, map_location=self.device, weights_only=True)
        if not self.config.same_run(state["config"]):
            raise ValueError(
                f"{self.checkpoint_path} belongs to a run with other parameters; "
                "use another --out or delete it"
            )
        self.trainer.load_state_dict(state["trainer"])
        arrays = {k: state["data"][k].cpu().numpy() for k in _DATA_KEYS}
        self.data = Transitions(**arrays)
        self.records = list(state["records"])
        self.rng.bit_generator.state = state["rng"]
        self.generator.set_state(state["torch_generator"].cpu())
        if state["recalibrator"] is not None:
            self.recalibrator = DimensionwiseRecalibrator.from_state(state["recalibrator"])
        self.wall_seconds = float(state["wall_seconds"])

    def _save(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        assert self.data is not None  # noqa: S101 - internal invariant, not input checking
        state = {
            "config": self.config.to_dict(),
            "trainer": self.trainer.state_dict(),
            "data": {k: torch.as_tensor(getattr(self.data, k)) for k in _DATA_KEYS},
            "records": self.records,
            "rng": self.rng.bit_generator.state,
            "torch_generator": self.generator.get_state(),
            "recalibrator": None
            if self.recalibrator is None
            else _lists(self.recalibrator.to_state()),
            "wall_seconds": self.wall_seconds,
        }
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(state, tmp)
        with tmp.open("rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, self.checkpoint_path)
        (self.run_dir / "trials.json").write_text(json.dumps(self.records, indent=1))

    # -- the loop ----------------------------------------------------------------------------
    @property
    def trials_done(self) -> int:
        return len(self.records)

    def _episode_seed(self, trial: int) -> int:
        return self.config.seed * 100_003 + trial

    def _random_trial(self) -> dict[str, Any]:
        """Random episodes until ``steps_per_trial`` transitions [ours: a task that terminates
        early, like InvertedPendulum, would otherwise start from a handful of transitions]."""
        policy = uniform_policy(self.low, self.high, self.rng)
        parts, returns = [], []
        while sum(len(p) for p in parts) < self.config.steps_per_trial:
            k = len(parts)
            traj, ret = run_episode(self.env, policy, self._episode_seed(0) + 7919 * k, k)
            parts.append(traj)
            returns.append(ret)
        self.data = concatenate(parts)
        return {
            "trial": 0,
            "return": returns[0],
            "episodes": len(parts),
            "mean_return": float(np.mean(returns)),
            "steps": len(self.data),
            "policy": "random",
        }

    def _model_trial(self, trial: int, on_step: Callable[[], None] | None) -> dict[str, Any]:
        c = self.config
        assert self.data is not None  # noqa: S101 - trial 0 always comes first
        train, held = random_split(len(self.data), c.calibration_fraction, self.rng)
        d_train, d_cal = self.data.take(train), self.data.take(held)
        t0 = time.perf_counter()
        losses = self.trainer.train(
            model_inputs(d_train.obs, d_train.act), d_train.next_obs - d_train.obs, self.rng
        )
        raw = Dynamics(self.model, c.propagation)  # type: ignore[arg-type]
        recal = DimensionwiseRecalibrator(c.recalibrator, seed=c.seed + trial)  # type: ignore[arg-type]
        recal.fit(transition_pits(raw, d_cal))
        self.recalibrator = recal
        train_seconds = time.perf_counter() - t0
        acting = Dynamics(self.model, c.propagation, recal if c.calibrate else None)  # type: ignore[arg-type]
        agent = MPCAgent(
            acting,
            self.task.reward,
            self.task.termination,
            self.low,
            self.high,
            MPCConfig(c.horizon, c.population, c.elites, c.iterations, c.particles),
            self.rng,
            self.generator,
        )
        t1 = time.perf_counter()
        episode = int(self.data.episode.max()) + 1
        traj, ret = run_episode(self.env, agent.act, self._episode_seed(trial), episode, on_step)
        act_seconds = time.perf_counter() - t1
        report = calibration_report(raw, recal, traj)
        self.data = concatenate([self.data, traj])
        return {
            "trial": trial,
            "return": ret,
            "steps": len(traj),
            "policy": "mpc",
            "train_size": len(d_train),
            "cal_size": len(d_cal),
            "train_loss": losses[-1],
            "train_seconds": train_seconds,
            "plan_seconds_per_step": act_seconds / max(len(traj), 1),
            **{f"newest_{k}": v for k, v in report.items()},
        }

    def run(
        self,
        on_trial: TrialCallback | None = None,
        on_step: Callable[[], None] | None = None,
        stop_after: int | None = None,
    ) -> dict[str, Any]:
        """Run trials up to ``config.trials`` (or ``stop_after`` of them in this call)."""
        done_here = 0
        while self.trials_done < self.config.trials:
            if stop_after is not None and done_here >= stop_after:
                break
            t0 = time.perf_counter()
            trial = self.trials_done
            record = self._random_trial() if trial == 0 else self._model_trial(trial, on_step)
            record["env_steps"] = len(self.data) if self.data is not None else 0
            record["seconds"] = time.perf_counter() - t0
            self.wall_seconds += record["seconds"]
            self.records.append(record)
            self._save()
            done_here += 1
            if on_trial is not None:
                on_trial(self.config, record)
        return self.result()

    def result(self) -> dict[str, Any]:
        """The run's object for ``results.json`` (CONTRACT: one object per run)."""
        returns = [r["return"] for r in self.records]
        model = [r for r in self.records if r["policy"] == "mpc"]
        metrics: dict[str, Any] = {
            "returns": returns,
            "final_return": returns[-1] if returns else None,
            "best_return": max(returns) if returns else None,
            "mean_return_after_random": float(np.mean(returns[1:])) if len(returns) > 1 else None,
            "env_steps": self.records[-1]["env_steps"] if self.records else 0,
        }
        for key in ("newest_cal_error_raw", "newest_cal_error_recal", "newest_nll"):
            values = [r[key] for r in model]
            metrics[f"mean_{key}"] = float(np.mean(values)) if values else None
        return {
            "task": self.config.env,
            "policy": self.config.variant,
            "seed": self.config.seed,
            "metrics": metrics,
            "trials": self.records,
            "params": self.config.to_dict(),
            "wall_seconds": self.wall_seconds,
            "version": _package_version(),
        }


def run_pets(
    config: RunConfig,
    out: Path,
    on_trial: TrialCallback | None = None,
    on_step: Callable[[], None] | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) one PETS run under ``out/runs/<run_id>``; returns its result object."""
    run_dir = out / "runs" / config.run_id
    legacy = config.legacy_run_id
    if legacy is not None and not run_dir.exists() and (out / "runs" / legacy).exists():
        run_dir = out / "runs" / legacy  # resume a run made before the rename
    run = PetsRun(config, run_dir)
    try:
        return run.run(on_trial, on_step, stop_after)
    finally:
        run.env.close()
