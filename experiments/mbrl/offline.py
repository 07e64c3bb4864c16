"""``caldec mbrl collect`` and ``caldec mbrl replay``: logged transitions in, diagnostics out.

Replay holds out the last ``test_fraction`` of the episodes (at least one) as test
trajectories, splits the rest 80/20 at random into training and calibration data, fits the
ensemble, fits the isotonic and both sigmoid recalibrators per dimension on the calibration
data, and reports on the test trajectories: NLL, calibration error raw and recalibrated (each
recalibrator), sharpness, reliability curves, and k-step RMSE of the mean prediction.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.progress import Progress  # noqa: E402

from caldec.experiments.mbrl.episodes import make_env, run_episode, uniform_policy  # noqa: E402
from caldec.experiments.mbrl.pets import CHECKPOINT, _package_version  # noqa: E402
from caldec.models.calibration.metrics import thresholds  # noqa: E402
from caldec.models.errors import ModelInputError  # noqa: E402
from caldec.models.mbrl.dynamics import Dynamics  # noqa: E402
from caldec.models.mbrl.ensemble import EnsembleConfig, GaussianEnsemble  # noqa: E402
from caldec.models.mbrl.evaluation import calibration_report, k_step_error, transition_pits  # noqa: E402
from caldec.models.mbrl.mpc import MPCAgent, MPCConfig  # noqa: E402
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator  # noqa: E402
from caldec.models.mbrl.tasks import get_task  # noqa: E402
from caldec.models.mbrl.training import EnsembleTrainer, TrainingConfig, model_inputs  # noqa: E402
from caldec.models.mbrl.transitions import (  # noqa: E402
    Transitions,
    concatenate,
    load_transitions,
    random_split,
    save_transitions,
)


def _checkpoint_agent(env_id: str, run_dir: Path, seed: int) -> tuple[MPCAgent, dict[str, Any]]:
    """The MPC agent of a PETS run's checkpoint (with its last recalibrator if calibrated)."""
    path = run_dir / CHECKPOINT
    if not path.exists():
        raise ModelInputError(f"no {CHECKPOINT} in {run_dir}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    c = state["config"]
    if c["env"] != env_id:
        raise ModelInputError(f"{run_dir} is a {c['env']} run, not {env_id}")
    env = make_env(env_id, 1)
    low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
    obs_dim = int(np.prod(env.observation_space.shape or (1,)))
    env.close()
    model = GaussianEnsemble(
        EnsembleConfig(obs_dim, len(low), c["ensemble_size"], c["hidden"], c["layers"])
    )
    model.load_state_dict(state["trainer"]["model"])
    model.eval()
    recal = None
    if c["calibrate"] and state["recalibrator"] is not None:
        recal = DimensionwiseRecalibrator.from_state(state["recalibrator"])
    task = get_task(env_id)
    agent = MPCAgent(
        Dynamics(model, c["propagation"], recal),
        task.reward,
        task.termination,
        low,
        high,
        MPCConfig(c["horizon"], c["population"], c["elites"], c["iterations"], c["particles"]),
        np.random.default_rng(seed),
        torch.Generator().manual_seed(seed),
    )
    return agent, c


def collect(
    env_id: str,
    out: Path,
    episodes: int,
    steps: int,
    seed: int,
    policy: str = "random",
    checkpoint: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Record ``episodes`` episodes of at most ``steps`` steps to ``out`` (.npz)."""
    get_task(env_id)  # fail early on an unknown task
    env = make_env(env_id, steps)
    rng = np.random.default_rng(seed)
    if policy == "random":
        act = uniform_policy(env.action_space.low, env.action_space.high, rng)  # type: ignore[attr-defined]
        reset = None
    elif policy == "checkpoint":
        if checkpoint is None:
            raise ModelInputError("--policy checkpoint needs --checkpoint RUN_DIR")
        agent, _ = _checkpoint_agent(env_id, checkpoint, seed)
        act, reset = agent.act, agent.reset
    else:
        raise ModelInputError(f"unknown policy {policy!r}; use 'random' or 'checkpoint'")
    parts, returns = [], []
    with Progress(disable=not progress) as bar:
        task = bar.add_task(f"collect {env_id}", total=episodes)
        for k in range(episodes):
            if reset is not None:
                reset()
            traj, ret = run_episode(env, act, seed * 100_003 + k, k)
            parts.append(traj)
            returns.append(ret)
            bar.advance(task)
    env.close()
    data = concatenate(parts)
    save_transitions(data, out)
    return {
        "env": env_id,
        "policy": policy,
        "episodes": episodes,
        "transitions": len(data),
        "returns": returns,
        "out": str(out),
    }


def _split_episodes(data: Transitions, test_fraction: float) -> tuple[Transitions, Transitions]:
    ids = list(dict.fromkeys(data.episode.tolist()))
    if len(ids) < 2:
        # one long episode: hold out its last part in time
        cut = int(round(len(data) * (1 - test_fraction)))
        if cut < 2 or cut >= len(data):
            raise ModelInputError("need at least 2 episodes, or one long enough to split")
        index = np.arange(len(data))
        return data.take(index[:cut]), data.take(index[cut:])
    n_test = max(1, int(round(len(ids) * test_fraction)))
    test_ids = np.asarray(ids[-n_test:])
    mask = np.isin(data.episode, test_ids)
    return data.take(~mask), data.take(mask)


def replay(
    transitions: Path,
    out: Path,
    *,
    seed: int = 0,
    epochs: int = 50,
    hidden: int = 200,
    layers: int = 3,
    ensemble_size: int = 5,
    propagation: str = "ds",
    calibration_fraction: float = 0.2,
    test_fraction: float = 0.2,
    ks: tuple[int, ...] = (1, 5, 10),
    plots: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Fit, recalibrate and evaluate offline; writes results.json, results.md, reliability.png."""
    t0 = time.perf_counter()
    data = load_transitions(transitions)
    fit_data, test = _split_episodes(data, test_fraction)
    rng = np.random.default_rng(seed)
    train_idx, cal_idx = random_split(len(fit_data), calibration_fraction, rng)
    train, cal = fit_data.take(train_idx), fit_data.take(cal_idx)
    if len(cal) < 2:
        raise ModelInputError("too few transitions for a calibration split")
    model = GaussianEnsemble(
        EnsembleConfig(data.obs_dim, data.act_dim, ensemble_size, hidden, layers, seed=seed)
    )
    trainer = EnsembleTrainer(model, TrainingConfig(epochs=1))
    losses: list[float] = []
    with Progress(disable=not progress) as bar:
        task = bar.add_task("training the ensemble", total=epochs)
        for _ in range(epochs):
            losses += trainer.train(
                model_inputs(train.obs, train.act), train.next_obs - train.obs, rng
            )
            bar.advance(task)
    dynamics = Dynamics(model, propagation)  # type: ignore[arg-type]
    pits = transition_pits(dynamics, cal)
    reports: dict[str, Any] = {}
    for kind in ("isotonic", "sigmoid", "sigmoid-logit"):
        recal = DimensionwiseRecalibrator(kind, seed=seed).fit(pits)  # type: ignore[arg-type]
        reports[kind] = calibration_report(dynamics, recal, test)
    result = {
        "task": str(transitions),
        "policy": f"pe-{propagation}",
        "seed": seed,
        "metrics": {
            "nll": reports["isotonic"]["nll"],
            "sharpness": reports["isotonic"]["sharpness"],
            "cal_error_raw": reports["isotonic"]["cal_error_raw"],
            "cal_error_isotonic": reports["isotonic"]["cal_error_recal"],
            "cal_error_sigmoid": reports["sigmoid"]["cal_error_recal"],
            "cal_error_sigmoid_logit": reports["sigmoid-logit"]["cal_error_recal"],
            "k_step_rmse": k_step_error(dynamics, test, ks),
            "final_train_loss": losses[-1],
        },
        "details": reports,
        "sizes": {
            "train": len(train),
            "cal": len(cal),
            "test": len(test),
            "test_episodes": len(test.episodes()),
        },
        "params": {
            "epochs": epochs,
            "hidden": hidden,
            "layers": layers,
            "ensemble_size": ensemble_size,
            "propagation": propagation,
            "calibration_fraction": calibration_fraction,
            "test_fraction": test_fraction,
        },
        "wall_seconds": time.perf_counter() - t0,
        "version": _package_version(),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps([result], indent=1))
    m = result["metrics"]
    k_rows = " | ".join(f"{k}-step {v:.4f}" for k, v in m["k_step_rmse"].items())
    (out / "results.md").write_text(
        f"# Offline replay of {transitions.name}\n\n"
        f"Train {len(train)}, calibration {len(cal)}, test {len(test)} transitions "
        f"({result['sizes']['test_episodes']} held-out episodes).\n\n"
        "| metric | value |\n|---|---|\n"
        f"| NLL (nats per dim) | {m['nll']:.3f} |\n"
        f"| calibration error, raw | {m['cal_error_raw']:.4f} |\n"
        f"| calibration error, isotonic | {m['cal_error_isotonic']:.4f} |\n"
        f"| calibration error, sigmoid-on-p | {m['cal_error_sigmoid']:.4f} |\n"
        f"| calibration error, sigmoid-on-logit(p) | {m['cal_error_sigmoid_logit']:.4f} |\n"
        f"| sharpness (mean variance) | {m['sharpness']:.3g} |\n"
        f"| RMSE of the mean prediction | {k_rows} |\n"
    )
    if plots:
        fig, ax = plt.subplots(figsize=(4.5, 4.2))
        levels = thresholds()
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        ax.plot(levels, reports["isotonic"]["reliability_raw"], marker="o", label="raw")
        for kind in ("isotonic", "sigmoid", "sigmoid-logit"):
            ax.plot(
                levels,
                reports[kind]["reliability_recal"],
                marker="s",
                linestyle="--",
                label=f"{kind}",
            )
        ax.set(title="reliability on held-out episodes", xlabel="expected", ylabel="observed")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "reliability.png", dpi=110)
        plt.close(fig)
    return result
