"""Benchmark: caldec's PETS against Meta's mbrl-lib on the same configuration, on this machine.

Run in the benchmark environment (``bash bench/mbrl_lib_env.sh`` makes it; mbrl-lib's pins
conflict with ours):

    bench/.venv-mbrl-lib/bin/python bench/mbrl_lib_yardstick.py [--tasks ...] [--steps 3]

For each task, with the same ensemble (5 members, the task's width and depth, SiLU), CEM
population, elites, iterations, horizon and particles, both libraries in one process and one
torch thread:

1. **Seconds per planning step** (``agent.act`` from real states, the median of ``--steps``
   after one warm-up step, the two libraries alternated). The propagations are paired by what
   they compute: caldec's DS (every particle through all 5 members, moment-matched) against
   mbrl-lib's ``expectation`` (every particle through all members, averaged), and caldec's TS
   against mbrl-lib's ``fixed_model`` (each particle through its own member). caldec's DS
   with a recalibrator gives the cost of the calibrated draw.
2. **One-step NLL** of the two ensembles trained on the same random-policy transitions (the
   same epochs, batch size, learning rate and bootstrap), on held-out episodes: the mean
   Gaussian NLL per dimension of the moment-matched prediction of ``next_obs``.

Prints a table and writes ``--out`` .json and .md (default bench/out/mbrl_lib_yardstick).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import mbrl.models as mbrl_models
import mbrl.planning as mbrl_planning
import mbrl.util.common as mbrl_common
import numpy as np
import omegaconf
import torch

from caldec.experiments.mbrl.episodes import make_env, uniform_policy
from caldec.models.mbrl.dynamics import Dynamics
from caldec.models.mbrl.ensemble import EnsembleConfig, GaussianEnsemble
from caldec.models.mbrl.evaluation import gaussian_nll, predictive_numpy
from caldec.models.mbrl.mpc import MPCAgent, MPCConfig
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.tasks import get_task
from caldec.models.mbrl.training import EnsembleTrainer, TrainingConfig, model_inputs

OUT = Path("bench/out")
PAIRS = (("ds", "expectation"), ("ts", "fixed_model"))


def collect(env_id: str, transitions: int, steps: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Random-policy episodes (of at most ``steps``) of the real environment, until they hold
    ``transitions`` transitions."""
    env = make_env(env_id, steps)
    rng = np.random.default_rng(seed)
    policy = uniform_policy(env.action_space.low, env.action_space.high, rng)
    out: list[dict[str, np.ndarray]] = []
    e = 0
    while sum(len(x["obs"]) for x in out) < transitions:
        e += 1
        obs, _ = env.reset(seed=seed + e)
        rows: dict[str, list[np.ndarray]] = {"obs": [], "act": [], "next_obs": [], "rew": []}
        for _ in range(steps):
            act = policy(obs)
            nxt, rew, terminated, truncated, _ = env.step(act.astype(np.float32))
            for name, value in (("obs", obs), ("act", act), ("next_obs", nxt), ("rew", rew)):
                rows[name].append(np.asarray(value, dtype=np.float64))
            obs = nxt
            if terminated or truncated:
                break
        out.append({k: np.array(v) for k, v in rows.items()})
    env.close()
    return out


def _stack(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}


def mbrl_lib_model(obs_dim: int, act_dim: int, hidden: int, layers: int, propagation: str) -> Any:
    cfg = omegaconf.OmegaConf.create({
        "dynamics_model": {
            "_target_": "mbrl.models.GaussianMLP", "_recursive_": False,  # hydra >= 1.1
            "device": "cpu", "num_layers": layers,
            "ensemble_size": 5, "hid_size": hidden, "in_size": "???", "out_size": "???",
            "deterministic": False, "propagation_method": propagation,
            "activation_fn_cfg": {"_target_": "torch.nn.SiLU"},
        },
        "algorithm": {"learned_rewards": False, "target_is_delta": True, "normalize": True},
        "overrides": {},
    })  # fmt: skip
    return mbrl_common.create_one_dim_tr_model(cfg, (obs_dim,), (act_dim,))


def _buffer(data: dict[str, np.ndarray], seed: int) -> Any:
    n, obs_dim, act_dim = len(data["obs"]), data["obs"].shape[1], data["act"].shape[1]
    buffer = mbrl_common.create_replay_buffer(
        omegaconf.OmegaConf.create({"algorithm": {"dataset_size": n}, "overrides": {}}),
        (obs_dim,), (act_dim,), rng=np.random.default_rng(seed),
    )  # fmt: skip
    zeros = np.zeros(n, dtype=bool)
    buffer.add_batch(data["obs"].astype(np.float32), data["act"].astype(np.float32),
                     data["next_obs"].astype(np.float32), data["rew"].astype(np.float32),
                     zeros, zeros)  # fmt: skip
    return buffer


def train_both(
    train: dict[str, np.ndarray], hidden: int, layers: int, epochs: int, seed: int
) -> tuple[GaussianEnsemble, Any, dict[str, float]]:
    obs_dim, act_dim = train["obs"].shape[1], train["act"].shape[1]
    torch.manual_seed(seed)
    ours = GaussianEnsemble(EnsembleConfig(obs_dim, act_dim, 5, hidden, layers, seed=seed))
    t0 = time.perf_counter()
    EnsembleTrainer(ours, TrainingConfig(epochs=epochs, batch_size=32, learning_rate=1e-3)).train(
        model_inputs(train["obs"], train["act"]), train["next_obs"] - train["obs"],
        np.random.default_rng(seed),
    )  # fmt: skip
    ours_s = time.perf_counter() - t0
    torch.manual_seed(seed)
    theirs = mbrl_lib_model(obs_dim, act_dim, hidden, layers, "expectation")
    buffer = _buffer(train, seed)
    theirs.update_normalizer(buffer.get_all())
    iterator, _ = mbrl_common.get_basic_buffer_iterators(
        buffer, 32, 0.0, ensemble_size=5, shuffle_each_epoch=True, bootstrap_permutes=False
    )
    t0 = time.perf_counter()
    mbrl_models.ModelTrainer(theirs, optim_lr=1e-3, weight_decay=5e-5).train(
        iterator, num_epochs=epochs, evaluate=False, silent=True
    )
    theirs_s = time.perf_counter() - t0
    params = {
        "caldec_parameters": sum(p.numel() for p in ours.parameters()),
        "mbrl_lib_parameters": sum(p.numel() for p in theirs.model.parameters()),
        "caldec_train_s": ours_s,
        "mbrl_lib_train_s": theirs_s,
    }
    return ours, theirs, params


@torch.no_grad()
def nll_both(ours: GaussianEnsemble, theirs: Any, test: dict[str, np.ndarray]) -> dict[str, float]:
    mean, std = predictive_numpy(Dynamics(ours, "ds"), test["obs"], test["act"])
    caldec_nll = gaussian_nll(mean[0], std[0], test["next_obs"])
    theirs.model.eval()
    x = theirs._get_model_input(test["obs"].astype(np.float32), test["act"].astype(np.float32))
    means, logvars = theirs.model.forward(x, use_propagation=False)  # (E, N, D)
    mu = means.mean(dim=0)
    var = logvars.exp().mean(dim=0) + ((means - mu) ** 2).mean(dim=0)
    lib_mean = test["obs"] + mu.double().numpy()
    lib_nll = gaussian_nll(lib_mean, var.sqrt().double().numpy(), test["next_obs"])
    return {"caldec_nll": caldec_nll, "mbrl_lib_nll": lib_nll}


def _caldec_agent(env_id: str, model: GaussianEnsemble, propagation: str, calibrated: bool,
                  low: np.ndarray, high: np.ndarray, s: dict[str, int]) -> MPCAgent:  # fmt: skip
    task = get_task(env_id)
    recal = None
    if calibrated:
        pit = np.random.default_rng(0).uniform(size=(500, model.config.obs_dim))
        recal = DimensionwiseRecalibrator("sigmoid-logit").fit(pit)
    config = MPCConfig(s["horizon"], s["population"], s["elites"], s["iterations"], s["particles"])
    return MPCAgent(Dynamics(model, propagation, recal), task.reward, task.termination,  # type: ignore[arg-type]
                    low, high, config, np.random.default_rng(0),
                    torch.Generator().manual_seed(0))  # fmt: skip


def _mbrl_lib_agent(env_id: str, env: Any, model: Any, s: dict[str, int]) -> Any:
    task = get_task(env_id)

    def reward_fn(act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return task.reward(next_obs, act, next_obs).unsqueeze(-1)  # these rewards read next_obs

    def term_fn(act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return task.termination(next_obs).unsqueeze(-1)

    model_env = mbrl_models.ModelEnv(env, model, term_fn, reward_fn,
                                     generator=torch.Generator().manual_seed(0))  # fmt: skip
    agent_cfg = omegaconf.OmegaConf.create({
        "_target_": "mbrl.planning.TrajectoryOptimizerAgent", "_recursive_": False,
        "planning_horizon": s["horizon"],
        "replan_freq": 1, "verbose": False, "action_lb": "???", "action_ub": "???",
        "optimizer_cfg": {
            "_target_": "mbrl.planning.CEMOptimizer", "num_iterations": s["iterations"],
            "elite_ratio": s["elites"] / s["population"], "population_size": s["population"],
            "alpha": 0.1, "device": "cpu", "lower_bound": "???", "upper_bound": "???",
            "return_mean_elites": True, "clipped_normal": False,
        },
    })  # fmt: skip
    return mbrl_planning.create_trajectory_optim_agent_for_model(
        model_env, agent_cfg, num_particles=s["particles"]
    )


def time_agents(env_id: str, agents: dict[str, Any], steps: int) -> dict[str, float]:
    """Median seconds per ``act``, the agents alternated step by step from the same states."""
    env = make_env(env_id, 1000)
    obs, _ = env.reset(seed=0)
    times: dict[str, list[float]] = {name: [] for name in agents}
    for agent in agents.values():  # warm-up
        agent.act(obs)
    for _ in range(steps):
        action = None
        for name, agent in agents.items():
            t0 = time.perf_counter()
            a = agent.act(obs)
            times[name].append(time.perf_counter() - t0)
            action = a if action is None else action
        obs, _, terminated, truncated, _ = env.step(np.asarray(action, dtype=np.float32))
        if terminated or truncated:
            obs, _ = env.reset(seed=1)
    env.close()
    return {name: statistics.median(t) for name, t in times.items()}


@torch.no_grad()
def time_draws(env_id: str, reps: int) -> dict[str, Any]:
    """The draw alone: ``Dynamics.sample_next`` (the ensemble's DS prediction and the sample) on
    one planning call's rows (population x particles) with plain normal draws and with
    recalibrated ones, alternated ``reps`` times; medians."""
    s = get_task(env_id).settings.__dict__
    env = make_env(env_id, 1000)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    model = GaussianEnsemble(EnsembleConfig(obs_dim, act_dim, 5, s["hidden"], s["layers"]))
    model.eval()
    recal = DimensionwiseRecalibrator("sigmoid-logit").fit(
        np.random.default_rng(0).uniform(size=(500, obs_dim))
    )
    raw, cal = Dynamics(model, "ds"), Dynamics(model, "ds", recal)
    rows = s["population"] * s["particles"]
    obs = torch.randn(rows, obs_dim, generator=torch.Generator().manual_seed(1))
    act = torch.rand(rows, act_dim, generator=torch.Generator().manual_seed(2)) * 2 - 1
    gen = torch.Generator().manual_seed(0)
    times: dict[str, list[float]] = {"raw": [], "calibrated": []}
    for _ in range(reps + 1):  # the first round warms up
        for name, dynamics in (("raw", raw), ("calibrated", cal)):
            t0 = time.perf_counter()
            dynamics.sample_next(obs, act, gen)
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    return {"task": env_id, "rows": rows, "reps": reps, "seconds_per_call": med,
            "calibrated_draw_overhead": med["calibrated"] / med["raw"] - 1}  # fmt: skip


def run_task(env_id: str, steps: int, epochs: int, transitions: int, seed: int) -> dict[str, Any]:
    s = get_task(env_id).settings.__dict__
    episodes_data = collect(env_id, transitions, 200, seed)
    cut = max(1, len(episodes_data) // 5)  # the last fifth of the episodes is the test set
    train, test = _stack(episodes_data[:-cut]), _stack(episodes_data[-cut:])
    ours, theirs, params = train_both(train, s["hidden"], s["layers"], epochs, seed)
    row: dict[str, Any] = {"task": env_id, "settings": {k: s[k] for k in (
        "horizon", "population", "elites", "iterations", "particles", "hidden", "layers")},
        "train_transitions": len(train["obs"]), "test_transitions": len(test["obs"]),
        "epochs": epochs, **params, **nll_both(ours, theirs, test)}  # fmt: skip
    env = make_env(env_id, 1000)
    low, high = env.action_space.low, env.action_space.high
    timings: dict[str, float] = {}
    for ours_prop, lib_prop in PAIRS:
        lib_model = mbrl_lib_model(ours.config.obs_dim, ours.config.act_dim, s["hidden"],
                                   s["layers"], lib_prop)  # fmt: skip
        lib_model.load_state_dict(theirs.state_dict())
        raw = _caldec_agent(env_id, ours, ours_prop, False, low, high, s)
        agents = {f"caldec {ours_prop}": raw,
                  f"mbrl-lib {lib_prop}": _mbrl_lib_agent(env_id, env, lib_model, s)}  # fmt: skip
        if ours_prop == "ds":
            agents["caldec ds calibrated"] = _caldec_agent(env_id, ours, "ds", True, low, high, s)
        timings.update(time_agents(env_id, agents, steps))
    env.close()
    row["seconds_per_step"] = timings
    row["ratio_ds_vs_expectation"] = timings["caldec ds"] / timings["mbrl-lib expectation"]
    row["ratio_ts_vs_fixed_model"] = timings["caldec ts"] / timings["mbrl-lib fixed_model"]
    row["calibrated_draw_overhead"] = timings["caldec ds calibrated"] / timings["caldec ds"] - 1
    return row


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| task | settings (pop/elites/iters, horizon, particles, ensemble) | caldec DS | "
        "mbrl-lib expectation | ratio | caldec TS | mbrl-lib fixed_model | ratio | "
        "calibrated DS vs raw | one-step NLL caldec / mbrl-lib |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s, t = r["settings"], r["seconds_per_step"]
        lines.append(
            f"| {r['task']} | {s['population']}/{s['elites']}/{s['iterations']}, {s['horizon']}, "
            f"{s['particles']}, 5 x ({s['layers']} x {s['hidden']}) | {t['caldec ds']:.3f} s | "
            f"{t['mbrl-lib expectation']:.3f} s | {r['ratio_ds_vs_expectation']:.2f} | "
            f"{t['caldec ts']:.3f} s | {t['mbrl-lib fixed_model']:.3f} s | "
            f"{r['ratio_ts_vs_fixed_model']:.2f} | {100 * r['calibrated_draw_overhead']:+.1f}% | "
            f"{r['caldec_nll']:.3f} / {r['mbrl_lib_nll']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="InvertedPendulum-v5,HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--transitions", type=int, default=2000, help="random-policy ones")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--draws", type=int, default=0,
                        help="only time the draw (sample_next), N alternated calls")  # fmt: skip
    parser.add_argument("--out", type=Path, default=OUT / "mbrl_lib_yardstick",
                        help="writes OUT.json and OUT.md")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.draws:
        draws = [time_draws(env_id, args.draws) for env_id in args.tasks.split(",")]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(draws, indent=1))
        print(json.dumps(draws, indent=1))
        return
    rows = []
    for env_id in args.tasks.split(","):
        row = run_task(env_id, args.steps, args.epochs, args.transitions, args.seed)
        rows.append(row)
        print(json.dumps(row, indent=1), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    args.out.with_suffix(".md").write_text(markdown(rows))
    print(markdown(rows))


if __name__ == "__main__":
    main()
