"""Speed of one decision (select + update) on the same stream, d = 50, K = 10, in process.

Compares caldec's LinUCB and CalLinUCB (with a fitted recalibrator) against Vowpal Wabbit
``--cb_explore_adf --squarecb`` through its Python bindings, MABWiser LinUCB (``predict`` +
``partial_fit`` per event) and the arithmetic floor: a bare numpy Sherman-Morrison loop with no
checks. Prints microseconds per decision and the ratios the issue asks for; writes
``OUT/bandit_speed.json``.

Usage: ``python bench/bandit_speed.py [--events 4000] [--repeats 3] [--out bench/out]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec import __version__  # noqa: E402
from caldec.experiments.bandits.peers import vw_example  # noqa: E402
from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig  # noqa: E402
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig  # noqa: E402

D, K = 50, 10
console = Console()


def stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, D))
    theta = rng.normal(size=(K, D)) / np.sqrt(D)
    return x, x @ theta.T + 0.1 * rng.normal(size=(n, K))


def caldec_loop(policy: LinUCB) -> Callable[[np.ndarray, np.ndarray], None]:
    def run(x: np.ndarray, r: np.ndarray) -> None:
        for t in range(x.shape[0]):
            arm, _ = policy.select(x[t])
            policy.update(arm, x[t], r[t, arm])

    return run


def floor_loop() -> Callable[[np.ndarray, np.ndarray], None]:
    a_inv = np.stack([np.eye(D)] * K)
    b = np.zeros((K, D))
    theta = np.zeros((K, D))

    def run(x: np.ndarray, r: np.ndarray) -> None:
        for t in range(x.shape[0]):
            xt = x[t]
            ax = (a_inv.reshape(K * D, D) @ xt).reshape(K, D)
            arm = int(np.argmax(theta @ xt + np.sqrt(ax @ xt)))
            u = ax[arm]
            a_inv[arm] -= np.outer(u, u) / (1.0 + xt @ u)
            b[arm] += r[t, arm] * xt
            theta[arm] = a_inv[arm] @ b[arm]

    return run


def vw_loop() -> Callable[[np.ndarray, np.ndarray], None]:
    import vowpalwabbit

    vw = vowpalwabbit.Workspace("--cb_explore_adf --squarecb -q UA --quiet --random_seed 0")
    rng = np.random.default_rng(0)

    def run(x: np.ndarray, r: np.ndarray) -> None:
        for t in range(x.shape[0]):
            pmf = np.asarray(vw.predict(vw_example(x[t], K)), dtype=np.float64)
            arm = int(rng.choice(K, p=pmf / pmf.sum()))
            vw.learn(vw_example(x[t], K, (arm, -float(r[t, arm]), float(pmf[arm]))))

    return run


def mabwiser_loop(x0: np.ndarray, r0: float) -> Callable[[np.ndarray, np.ndarray], None]:
    from mabwiser.mab import MAB, LearningPolicy

    mab = MAB(arms=list(range(K)), learning_policy=LearningPolicy.LinUCB(alpha=1.0), seed=0)
    mab.fit([0], [r0], x0[None])

    def run(x: np.ndarray, r: np.ndarray) -> None:
        for t in range(x.shape[0]):
            arm = int(mab.predict(x[t : t + 1]))
            mab.partial_fit([arm], [r[t, arm]], x[t : t + 1])

    return run


def timed(run: Callable[[np.ndarray, np.ndarray], None], x: np.ndarray, r: np.ndarray) -> float:
    start = time.perf_counter()
    run(x, r)
    return 1e6 * (time.perf_counter() - start) / x.shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--events", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    x, r = stream(args.events, seed=0)
    rng = np.random.default_rng(1)
    # The shipped CalLinUCB (the service's defaults: noise estimate, Gaussian predictive
    # forecast, quantile score) with a fitted recalibrator that widens the bound; and the
    # Bernoulli forecast with a Platt calibrator (its scores call the calibrator per request).
    cal = CalLinUCB(CalLinUCBConfig(n_arms=K, n_features=D, estimate_noise=True))
    cal.fit_recalibration(rng.integers(0, K, 500), rng.beta(0.5, 0.5, 500))
    binary = CalLinUCB(
        CalLinUCBConfig(n_arms=K, n_features=D, estimate_noise=True, reward_type="binary")
    )
    prob = rng.uniform(size=500)
    binary.fit_binary_calibration(
        rng.integers(0, K, 500), prob, (rng.uniform(size=500) < prob**2).astype(float)
    )
    cases: dict[str, tuple[Callable[[np.ndarray, np.ndarray], None], int]] = {
        "floor (bare numpy Sherman-Morrison)": (floor_loop(), args.events),
        "caldec LinUCB": (caldec_loop(LinUCB(LinUCBConfig(n_arms=K, n_features=D))), args.events),
        "caldec CalLinUCB": (caldec_loop(cal), args.events),
        "caldec CalLinUCB (binary, Platt)": (caldec_loop(binary), args.events),
        "Vowpal Wabbit squarecb": (vw_loop(), min(args.events, 2000)),
        "MABWiser LinUCB": (mabwiser_loop(x[0], float(r[0, 0])), min(args.events, 600)),
    }
    # Each case's state carries over between repeats; the best repeat is reported.
    us = {
        name: min(timed(run, x[:n], r[:n]) for _ in range(args.repeats))
        for name, (run, n) in cases.items()
    }
    table = Table(title=f"select + update per decision, d={D}, K={K} (best of {args.repeats})")
    table.add_column("implementation")
    table.add_column("us / decision", justify="right")
    for name, value in us.items():
        table.add_row(name, f"{value:.1f}")
    console.print(table)
    floor = us["floor (bare numpy Sherman-Morrison)"]
    ratios = {}
    for ours in ("caldec LinUCB", "caldec CalLinUCB", "caldec CalLinUCB (binary, Platt)"):
        ratios[ours] = {
            "vs Vowpal Wabbit (x faster, target >= 5)": us["Vowpal Wabbit squarecb"] / us[ours],
            "vs MABWiser (x faster, target >= 30)": us["MABWiser LinUCB"] / us[ours],
            "vs floor (x slower, target <= 1.5)": us[ours] / floor,
        }
        for label, value in ratios[ours].items():
            console.print(f"{ours} {label}: {value:.1f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bandit_speed.json").write_text(
        json.dumps(
            {
                "benchmark": "bandit_speed",
                "version": __version__,
                "d": D,
                "k": K,
                "us_per_decision": us,
                "ratios": ratios,
                "events": args.events,
            },
            indent=2,
        )
    )
    console.print(f"wrote {args.out / 'bandit_speed.json'}")


if __name__ == "__main__":
    main()
