"""Benchmark: a hybrid decision (arms described by features) against a disjoint one, in process.

100 arms, d = 20 context features, m = 10 arm features (the shared part over the context
crossed with the arm's features: 200 numbers), as issue 29 sizes it. Times per event, median of
``--repeats`` runs of ``--events`` events each: ``score`` (every arm's mean and bound, what a
decision computes) and ``update`` (one reward), for ``models.bandits.hybrid.HybridLinUCB`` and
for disjoint ``models.bandits.linucb.LinUCB`` on the same contexts; the ratio is the number.
Issue 29's target (at most 3x) is for a decision through the server (HTTP, logging), which this
in-process figure bounds from above.

Usage: ``python bench/hybrid_speed.py [--events 500] [--repeats 5] [--arms 100]``; the numbers
go to stdout and ``bench/out/hybrid_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec.models.bandits.hybrid import HybridLinUCB  # noqa: E402
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig  # noqa: E402


def _time(step, contexts: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    started = time.perf_counter()
    for i, x in enumerate(contexts):
        step(i, x)
    return (time.perf_counter() - started) / len(contexts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--events", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    d, m, k = 20, 10, args.arms
    rng = np.random.default_rng(0)
    features = rng.normal(size=(k, m))
    contexts = rng.normal(size=(args.events, d))
    rewards = rng.normal(size=args.events)
    arms = rng.integers(k, size=args.events)
    results: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        hybrid = HybridLinUCB(
            LinUCBConfig(n_arms=k, n_features=d, n_arm_features=m, alpha=1.0), features
        )
        disjoint = LinUCB(LinUCBConfig(n_arms=k, n_features=d, alpha=1.0))
        for name, model in (("hybrid", hybrid), ("disjoint", disjoint)):
            learn = _time(lambda i, x, m=model: m.update(int(arms[i]), x, rewards[i]), contexts)
            score = _time(lambda i, x, m=model: m.score(x), contexts)
            results.setdefault(f"{name}_update_us", []).append(learn * 1e6)
            results.setdefault(f"{name}_score_us", []).append(score * 1e6)
    summary = {key: round(statistics.median(v), 1) for key, v in results.items()}
    summary["score_ratio"] = round(summary["hybrid_score_us"] / summary["disjoint_score_us"], 2)
    summary["update_ratio"] = round(summary["hybrid_update_us"] / summary["disjoint_update_us"], 2)
    summary.update(arms=k, context_features=d, arm_features=m, events=args.events)
    print(json.dumps(summary, indent=2))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "hybrid_speed.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
