"""Benchmark: a hybrid decision (arms described by features) against a disjoint one.

100 arms, d = 20 context features, m = 10 arm features (the shared part over the context
crossed with the arm's features: 200 numbers), as issue 29 sizes it.

1. In process: times per event, median of ``--repeats`` runs of ``--events`` events each:
   ``score`` (every arm's mean and bound, what a decision computes) and ``update`` (one
   reward), for ``models.bandits.hybrid.HybridLinUCB`` and for disjoint
   ``models.bandits.linucb.LinUCB`` on the same contexts.
2. Through a real ``caldec serve`` (uvicorn, SQLite with fsync per commit): p50 and p99 of
   ``POST /choose-arm`` and of ``POST /webhooks/reward`` for a hybrid and a disjoint LinUCB
   policy on the same server, ``--requests`` each, ``--concurrency`` clients at once (1: the
   latency of one decision), after ``--warm`` rewarded decisions each. The server's BLAS
   threads are ``CALDEC_BLAS_THREADS`` (1 unless set). Issue 29's target: a hybrid decision
   at most 3x a disjoint one.

Usage: ``python bench/hybrid_speed.py [--events 500] [--repeats 5] [--arms 100]
[--requests 400] [--warm 300] [--concurrency 1] [--no-http]``; the numbers go to stdout and
``bench/out/hybrid_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from choose_arm import _free_port, _load, _start  # noqa: E402

from caldec.models.bandits.hybrid import HybridLinUCB  # noqa: E402
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig  # noqa: E402
from caldec.service.migrate import upgrade  # noqa: E402


def _time(step, contexts: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    started = time.perf_counter()
    for i, x in enumerate(contexts):
        step(i, x)
    return (time.perf_counter() - started) / len(contexts)


def _policy_latency(
    base: str, name: str, arms: list[str], features: np.ndarray, args: argparse.Namespace
) -> dict[str, Any]:
    """Warm ``name`` up, then time its decisions and their rewards, one client at a time."""
    rng = np.random.default_rng(1)
    d = args.context_features
    truth = rng.normal(size=(d, features.shape[1])) / np.sqrt(d)
    contexts = rng.normal(size=(args.warm + args.requests, d))
    offset = [0]
    sent: list[tuple[str, float]] = []

    def choose(client: httpx.Client, i: int) -> bool:
        x = contexts[offset[0] + i]
        r = client.post("/choose-arm", json={"policy": name, "context": x.tolist()})
        if r.status_code == 200:
            arm = arms.index(r.json()["arm"])
            sent.append((r.json()["event_id"], float(x @ truth @ features[arm])))
        return r.status_code == 200

    def reward(client: httpx.Client, i: int) -> bool:
        event, value = sent[i]
        r = client.post("/webhooks/reward", json={"event_id": event, "reward": value})
        return r.status_code == 200

    _load(base, args.warm, 1, choose)
    _load(base, args.warm, 1, reward)
    sent.clear()
    offset[0] = args.warm
    return {"choose": _load(base, args.requests, args.concurrency, choose),
            "reward": _load(base, args.requests, args.concurrency, reward)}  # fmt: skip


def _http(args: argparse.Namespace, features: np.ndarray) -> dict[str, Any]:
    """p50/p99 of decisions and rewards of a hybrid and a disjoint policy on one server."""
    arms = [f"item{i}" for i in range(features.shape[0])]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/hybrid.db"
        upgrade(url)
        port = _free_port()
        proc = _start(url, port, Path(tmp) / "server.log")
        base = f"http://127.0.0.1:{port}"
        try:
            for model in ("disjoint", "hybrid"):
                body: dict[str, Any] = {
                    "name": model, "algorithm": "linucb", "arms": arms,
                    "n_features": args.context_features, "exploration": "epsilon",
                    "epsilon": 0.2,
                }  # fmt: skip
                if model == "hybrid":
                    described = dict(zip(arms, features.tolist(), strict=True))
                    body.update(model="hybrid", arm_features=described)
                httpx.post(f"{base}/policies", json=body, timeout=60).raise_for_status()
                for what, numbers in _policy_latency(base, model, arms, features, args).items():
                    out[f"{model}_{what}"] = numbers
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
    for what in ("choose", "reward"):
        ratio = out[f"hybrid_{what}"]["p50_ms"] / out[f"disjoint_{what}"]["p50_ms"]
        out[f"{what}_p50_ratio"] = round(ratio, 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--events", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--requests", type=int, default=400)
    parser.add_argument("--warm", type=int, default=300)
    parser.add_argument("--concurrency", type=int, default=1, help="clients at once")
    parser.add_argument("--no-http", action="store_true", help="the in-process part only")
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
    if not args.no_http:
        args.context_features = d
        summary["http"] = _http(args, features)
    print(json.dumps(summary, indent=2))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "hybrid_speed.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
