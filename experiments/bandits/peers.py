"""Peer policies on the same stream, in the same process: MABWiser LinUCB and LinTS, Vowpal
Wabbit ``--cb_explore_adf`` (squarecb, epsilon-greedy), uniform random and the oracle."""

from __future__ import annotations

import time

import numpy as np

from caldec.experiments.bandits.policies import PolicySpec
from caldec.experiments.bandits.trace import Trace
from caldec.models.datasets.bandit_tasks import BanditTask


def run_peer(task: BanditTask, spec: PolicySpec, seed: int) -> Trace:
    runners = {
        "mabwiser-linucb": _mabwiser,
        "mabwiser-lints": _mabwiser,
        "vw": _vowpal_wabbit,
        "random": _random,
        "oracle": _oracle,
    }
    return runners[spec.family](task, spec, seed)


def _random(task: BanditTask, spec: PolicySpec, seed: int) -> Trace:
    start = time.perf_counter()
    chosen = np.random.default_rng(seed).integers(0, len(task.arms), size=task.n_rounds)
    return Trace(chosen=chosen.astype(np.int64), seconds=time.perf_counter() - start)


def _oracle(task: BanditTask, spec: PolicySpec, seed: int) -> Trace:
    start = time.perf_counter()
    return Trace(chosen=task.optimal_arms, seconds=time.perf_counter() - start)


def _mabwiser(task: BanditTask, spec: PolicySpec, seed: int) -> Trace:
    """``predict`` + ``partial_fit`` per event; the first arm is drawn at random to fit on."""
    from mabwiser.mab import MAB, LearningPolicy

    alpha = float(spec.params.get("alpha", 1.0))
    policy = (
        LearningPolicy.LinUCB(alpha=alpha, l2_lambda=1.0)
        if spec.family == "mabwiser-linucb"
        else LearningPolicy.LinTS(alpha=alpha)
    )
    arms = list(range(len(task.arms)))
    mab = MAB(arms=arms, learning_policy=policy, seed=seed)
    chosen = np.empty(task.n_rounds, dtype=np.int64)
    start = time.perf_counter()
    first = int(np.random.default_rng(seed).integers(0, len(arms)))
    chosen[0] = first
    mab.fit([first], [task.rewards[0, first]], task.contexts[:1])
    for t in range(1, task.n_rounds):
        x = task.contexts[t : t + 1]
        arm = int(mab.predict(x))
        chosen[t] = arm
        mab.partial_fit([arm], [task.rewards[t, arm]], x)
    return Trace(chosen=chosen, seconds=time.perf_counter() - start)


def vw_example(
    x: np.ndarray, n_arms: int, label: tuple[int, float, float] | None = None
) -> list[str]:
    """A ``--cb_explore_adf`` multi-line example: shared context, one line per action."""
    shared = "shared |U " + " ".join(f"f{j}:{v:.6g}" for j, v in enumerate(x) if v != 0.0)
    lines = [shared]
    for a in range(n_arms):
        prefix = f"0:{label[1]:.6g}:{label[2]:.6g} " if label is not None and label[0] == a else ""
        lines.append(f"{prefix}|A a{a}")
    return lines


def _vowpal_wabbit(task: BanditTask, spec: PolicySpec, seed: int) -> Trace:
    """Actions drawn from VW's pmf with a seeded generator; cost = -reward."""
    import vowpalwabbit

    vw = vowpalwabbit.Workspace(
        f"--cb_explore_adf {spec.params['args']} -q UA --quiet --random_seed {seed}"
    )
    rng = np.random.default_rng(seed)
    k = len(task.arms)
    chosen = np.empty(task.n_rounds, dtype=np.int64)
    start = time.perf_counter()
    for t in range(task.n_rounds):
        x = task.contexts[t]
        pmf = np.asarray(vw.predict(vw_example(x, k)), dtype=np.float64)
        pmf = pmf / pmf.sum()
        arm = int(rng.choice(k, p=pmf))
        chosen[t] = arm
        vw.learn(vw_example(x, k, (arm, -float(task.rewards[t, arm]), float(pmf[arm]))))
    vw.finish()
    return Trace(chosen=chosen, seconds=time.perf_counter() - start)
