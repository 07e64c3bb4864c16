"""Planning cost per environment step of PETS's CEM with the paper's settings, per task.

For each task: the task's ensemble (width, depth) and CEM settings (population, elites,
iterations, horizon, 20 particles, DS propagation through all 5 members), an untrained
ensemble (the cost does not depend on the weights), and ``--steps`` calls of ``agent.act``
from states of the real environment. Prints seconds per step and what one trial and the
paper's whole run would take at that rate; writes bench/out/mbrl_planning.json.

    python bench/mbrl_planning.py --tasks InvertedPendulum-v5,HalfCheetah-v5 --steps 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from caldec.experiments.mbrl.config import DEFAULT_RECALIBRATOR
from caldec.experiments.mbrl.episodes import make_env
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.mbrl.ensemble import EnsembleConfig, GaussianEnsemble
from caldec.models.mbrl.mpc import MPCAgent, MPCConfig
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.tasks import TASKS, get_task


def measure(
    env_id: str, steps: int, device: str, calibrated: bool, warmup: bool = True, **override: int
) -> dict:
    task = get_task(env_id)
    s = task.settings
    cfg = {**s.__dict__, **override}
    env = make_env(env_id, 1000)
    obs, _ = env.reset(seed=0)
    low, high = env.action_space.low, env.action_space.high
    model = GaussianEnsemble(
        EnsembleConfig(obs.size, low.size, 5, cfg["hidden"], cfg["layers"])
    ).to(device)
    model.eval()
    recal = None
    if calibrated:
        pit = np.random.default_rng(0).uniform(size=(500, obs.size))
        recal = DimensionwiseRecalibrator(DEFAULT_RECALIBRATOR).fit(pit)  # type: ignore[arg-type]
    agent = MPCAgent(
        Dynamics(model, "ds", recal),
        task.reward,
        task.termination,
        low,
        high,
        MPCConfig(
            cfg["horizon"],
            cfg["population"],
            cfg["elites"],
            cfg["iterations"],
            cfg["particles"],
        ),
        np.random.default_rng(0),
        torch.Generator(device=device).manual_seed(0),
    )
    if warmup:
        agent.act(obs)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        action = agent.act(obs)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        obs, *_ = env.step(action.astype(np.float32))
    env.close()
    per_step = float(np.median(times))
    rows = cfg["population"] * cfg["particles"] * 5
    return {
        "task": env_id,
        "calibrated": calibrated,
        "device": device,
        "threads": torch.get_num_threads(),
        "settings": {
            k: cfg[k]
            for k in (
                "horizon",
                "population",
                "elites",
                "iterations",
                "particles",
                "hidden",
                "layers",
            )
        },
        "settings_source": s.source,
        "rows_per_model_call": rows,
        "model_calls_per_step": cfg["horizon"] * cfg["iterations"],
        "seconds_per_step": per_step,
        "hours_per_trial": per_step * s.steps_per_trial / 3600,
        "days_for_paper_run": per_step * s.steps_per_trial * s.trials / 86400,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--variants", default="raw,calibrated", help="raw and/or calibrated")
    parser.add_argument("--no-warmup", action="store_true", help="skip the warm-up step")
    parser.add_argument("--out", type=Path, default=Path("bench/out/mbrl_planning.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for env_id in args.tasks.split(","):
        for variant in args.variants.split(","):
            calibrated = variant == "calibrated"
            r = measure(env_id, args.steps, args.device, calibrated, not args.no_warmup)
            rows.append(r)
            print(
                f"{env_id:22s} {'calibrated' if calibrated else 'raw':10s} "
                f"{r['seconds_per_step']:8.3f} s/step  ({r['rows_per_model_call']} rows x "
                f"{r['model_calls_per_step']} model calls)  trial {r['hours_per_trial']:.2f} h  "
                f"paper run {r['days_for_paper_run']:.1f} days",
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
