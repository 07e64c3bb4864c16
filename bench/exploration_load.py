"""Benchmark: ``POST /choose-arm`` under each exploration rule, in docs/load's setup.

One ``caldec serve`` (SQLite with fsync per commit, one worker), three CalLinUCB policies of 10
arms and 50 features that differ only in ``exploration`` (``ucb``, ``softmax``, ``thompson``
with its exact probability), each taught the same 600 rewards first. Maximum-rate
phases (``bench/loadgen.py``, closed loop, ``--connections`` keep-alive connections) alternate
between the policies for ``--rounds`` rounds, so machine drift hits all three alike; reported:
each rule's mean decisions/s and its ratio to ``ucb`` (target: at least 0.9), with p50/p99.
Also the in-process cost of one decision under each rule.

Usage: ``python bench/exploration_load.py [--duration 20] [--rounds 3] [--out bench/out]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from scipy.stats import norm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from load import ARMS, FEATURES, Server, _bodies, _loadgen  # noqa: E402

from caldec import __version__  # noqa: E402
from caldec.models.bandits.callinucb import CalLinUCB  # noqa: E402
from caldec.models.bandits.exploration import warm_up  # noqa: E402
from caldec.models.bandits.policy import PolicyConfig  # noqa: E402
from caldec.models.bandits.serving import ServedPolicy  # noqa: E402
from caldec.service.migrate import upgrade  # noqa: E402

console = Console()
RULES = ("ucb", "softmax", "thompson")


def _policy_body(rule: str) -> dict[str, Any]:
    return {
        "name": f"load-{rule}", "algorithm": "callinucb", "exploration": rule,
        "temperature": 0.05, "arms": [f"arm{i}" for i in range(ARMS)], "n_features": FEATURES,
    }  # fmt: skip


def _teach(port: int, rule: str, seed: int, n: int = 600) -> None:
    rng = np.random.default_rng(seed + 1)
    theta = rng.normal(size=(ARMS, FEATURES)) / np.sqrt(FEATURES)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
        client.post("/policies", json=_policy_body(rule)).raise_for_status()
        for _ in range(n):
            x = rng.normal(size=FEATURES)
            body = client.post(
                "/choose-arm", json={"policy": f"load-{rule}", "context": x.tolist()}
            ).json()
            arm = int(body["arm"].removeprefix("arm"))
            reward = float(x @ theta[arm] + 0.1 * rng.normal())
            client.post("/webhooks/reward", json={"event_id": body["event_id"], "reward": reward})


def in_process(seed: int, n: int = 3000) -> dict[str, float]:
    """Microseconds per decision (score, rule, probability) of a taught, recalibrated policy."""
    rng = np.random.default_rng(seed)
    warm_up()  # the compiled kernels, as the server loads them at start-up
    out = {}
    for rule in RULES:
        params = {"alpha": 1.0, "ridge": 1.0, "estimate_noise": True, "refactor_every": 256,
                  "calibration_fraction": 0.0, "exploration": rule,
                  "temperature": 0.05}  # fmt: skip
        config = PolicyConfig.from_stored("callinucb", params)
        policy = ServedPolicy(
            model=config.new_model(ARMS, FEATURES), serving=config.serving_rules()
        )
        x = rng.normal(size=(n, FEATURES))
        arms, pit = np.arange(600) % ARMS, np.empty(600)
        for i in range(600):  # prequential PIT values, as the server's refit collects them
            reward, scores = float(rng.normal()), policy.model.score(x[i])
            assert scores.expected is not None and scores.forecast_std is not None
            pit[i] = norm.cdf((reward - scores.expected[arms[i]]) / scores.forecast_std[arms[i]])
            policy.learn(int(arms[i]), x[i], reward)
        assert isinstance(policy.model, CalLinUCB)
        policy.model.fit_recalibration(arms, pit)  # served policies have refit by now too
        policy.choose(x[0], "warm")
        start = time.perf_counter()
        for i in range(n):
            policy.choose(x[i], f"e{i}")
        out[rule] = (time.perf_counter() - start) / n * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--connections", type=int, default=32)
    parser.add_argument("--log-level", default="warning")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    micro = in_process(args.seed)
    console.print({f"{k} us/decision": round(v, 1) for k, v in micro.items()})
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="caldec-explore-") as tmp:
        scratch = Path(tmp)
        url = f"sqlite:///{scratch / 'load.db'}"
        upgrade(url)
        server = Server(url, 1, scratch / "server.log", args.log_level)
        try:
            bodies = {}
            for rule in RULES:
                _teach(server.port, rule, args.seed)
                _bodies(scratch / "base.jsonl", args.seed)
                text = (scratch / "base.jsonl").read_text()
                bodies[rule] = scratch / f"{rule}.jsonl"
                bodies[rule].write_text(
                    text.replace('"policy": "load"', f'"policy": "load-{rule}"')
                )
            time.sleep(3.0)
            for round_ in range(args.rounds):
                for rule in RULES:
                    result = _loadgen(server.port, "/choose-arm", bodies[rule], "max", args, 1.0,
                                      args.duration)  # fmt: skip
                    runs.append({"rule": rule, "round": round_, **result})
                    console.print(
                        f"{rule} round {round_ + 1}: {result['throughput_per_s']:.0f}/s, p50 "
                        f"{result['p50_ms']:.1f} ms, p99 {result['p99_ms']:.1f} ms"
                    )
        finally:
            server.stop()
    summary = {}
    for rule in RULES:
        mine = [r for r in runs if r["rule"] == rule]
        summary[rule] = {
            "throughput_per_s": float(np.mean([r["throughput_per_s"] for r in mine])),
            "p50_ms": float(np.mean([r["p50_ms"] for r in mine])),
            "p99_ms": float(np.mean([r["p99_ms"] for r in mine])),
            "errors": int(sum(r.get("errors", 0) for r in mine)),
            "in_process_us": micro[rule],
        }
    for rule in RULES:
        summary[rule]["vs_ucb"] = (
            summary[rule]["throughput_per_s"] / summary["ucb"]["throughput_per_s"]
        )
        console.print(
            f"[bold]{rule}[/]: {summary[rule]['throughput_per_s']:.0f} decisions/s "
            f"({summary[rule]['vs_ucb']:.2f} x ucb; target >= 0.9), p50 "
            f"{summary[rule]['p50_ms']:.1f} ms, p99 {summary[rule]['p99_ms']:.1f} ms, "
            f"{micro[rule]:.0f} us in process"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "exploration_load.json").write_text(
        json.dumps({"version": __version__, "summary": summary, "runs": runs}, indent=1)
    )


if __name__ == "__main__":
    main()
