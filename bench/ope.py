"""Benchmark: off-policy evaluation and log export at a million decisions.

1. ``caldec ope``'s estimators over ``--rounds`` logged decisions (d = 50, K = 10, a seeded
   synthetic log): the cross-fitted reward model, then DM, IPS, SNIPS and DR each with a
   1,000-resample bootstrap interval and the effective sample size. Target: at most 10 s.
   A learning candidate is played along the log row by row (``models.bandits.offline``); its
   rate is measured on ``--candidate-rounds`` rows and reported beside, since at a million rows
   it, not the estimators, is what ``caldec ope`` spends its time on.
2. Export of ``--export-rounds`` logged decisions from a real SQLite file (made here by bulk
   inserts) as dsjson lines and as OBP ``.npz``: seconds, and the process's peak-memory growth
   at a tenth and at all of the rounds (flat memory: the two growths are about the same).
   Target: at most 20 s.

Usage: ``python bench/ope.py [--rounds 1000000] [--export-rounds 1000000] [--out bench/out]``.
Numbers go to stdout and ``OUT/ope.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from rich.console import Console

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec import __version__  # noqa: E402
from caldec.models.bandits.offline import LoggedStream, play_candidate  # noqa: E402
from caldec.models.bandits.policy import PolicyConfig  # noqa: E402
from caldec.models.ope.estimators import (  # noqa: E402
    ESTIMATORS,
    BootstrapConfig,
    LoggedFeedback,
    evaluate_candidate,
)
from caldec.models.ope.reward_model import cross_fitted_rewards  # noqa: E402

console = Console()
D, K = 50, 10


def _peak_mib() -> float:
    """This process's peak resident memory (``VmHWM``: unlike ``ru_maxrss``, it does not
    inherit the parent's peak across fork and exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def synthetic_log(n: int, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, D)) / np.sqrt(D)
    theta = rng.normal(size=(K, D))
    mean = x @ theta.T
    logging = np.exp(mean) / np.exp(mean).sum(axis=1, keepdims=True)  # a softmax logger
    logging = 0.9 * logging + 0.1 / K
    u = rng.uniform(size=(n, 1))
    actions = np.minimum((logging.cumsum(axis=1) < u).sum(axis=1), K - 1)
    rewards = mean[np.arange(n), actions] + rng.normal(scale=0.5, size=n)
    candidate = np.zeros((n, K))
    candidate[np.arange(n), mean.argmax(axis=1)] = 0.8
    candidate += 0.2 / K
    return {
        "x": x,
        "actions": actions,
        "rewards": rewards,
        "pscores": logging[np.arange(n), actions],
        "candidate": candidate,
        "truth": float(np.mean(np.sum(candidate * mean, axis=1))),
    }


def bench_estimators(n: int, seed: int) -> dict[str, Any]:
    log = synthetic_log(n, seed)
    feedback = LoggedFeedback.of(log["actions"], log["rewards"], log["pscores"], K)
    start = time.perf_counter()
    q = cross_fitted_rewards(log["x"], log["actions"], log["rewards"], K)
    fit = time.perf_counter() - start
    start = time.perf_counter()
    result = evaluate_candidate(feedback, log["candidate"], q, ESTIMATORS, BootstrapConfig(1000))
    est = time.perf_counter() - start
    values = {k: round(v["value"], 4) for k, v in result["estimates"].items()}
    return {
        "rounds": n,
        "reward_model_seconds": fit,
        "estimators_seconds": est,
        "total_seconds": fit + est,
        "truth": log["truth"],
        "values": values,
    }


def bench_candidate(n: int, seed: int) -> dict[str, Any]:
    log = synthetic_log(n, seed)
    params = {"alpha": 1.0, "ridge": 1.0, "estimate_noise": False, "refactor_every": 256,
              "exploration": "epsilon"}  # fmt: skip
    stream = LoggedStream(log["x"], log["actions"], log["rewards"], [f"e{i}" for i in range(n)])
    start = time.perf_counter()
    config = PolicyConfig.from_stored("linucb", params)
    play_candidate(config.new_model(K, D), config.serving_rules(), stream)
    seconds = time.perf_counter() - start
    return {"rounds": n, "seconds": seconds, "rounds_per_second": n / seconds}


def make_database(path: Path, n: int, seed: int) -> str:
    """A migrated SQLite file with one policy and ``n`` rewarded decisions."""
    from sqlalchemy import create_engine, insert

    from caldec.service.bandits.tables import DecisionRow, PolicyRow, RewardRow
    from caldec.service.migrate import upgrade

    url = f"sqlite:///{path}"
    upgrade(url)
    engine = create_engine(url)
    rng = np.random.default_rng(seed)
    arms = [f"arm{i}" for i in range(K)]
    now = datetime.now(UTC)
    with engine.begin() as conn:
        policy = {"name": "bench", "algorithm": "linucb", "arms": arms, "n_features": D,
                  "params": {}, "created_at": now}  # fmt: skip
        conn.execute(insert(PolicyRow), [policy])
        chunk = 20_000
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            x = rng.normal(size=(m, D)).round(4)
            a = rng.integers(0, K, size=m)
            decisions = []
            for i in range(m):
                scores = [{"arm": arm, "mean": 0.1, "std": 0.2, "ucb": 0.3} for arm in arms]
                probabilities = [0.91 if j == a[i] else 0.01 for j in range(K)]
                decisions.append({
                    "id": start + i + 1, "event_id": f"e{start + i}", "policy_id": 1,
                    "context": x[i].tolist(), "arm": arms[a[i]], "arm_index": int(a[i]),
                    "scores": scores, "model_version": 1, "is_calibration": False,
                    "created_at": now, "settled": None, "probability": 0.91, "eligible": None,
                    "probabilities": probabilities,
                })  # fmt: skip
            conn.execute(insert(DecisionRow), decisions)
            conn.execute(
                insert(RewardRow),
                [{"decision_id": start + i + 1, "policy_id": 1, "reward": float(i % 2),
                  "created_at": now, "source": "webhook"} for i in range(m)],
            )  # fmt: skip
    engine.dispose()
    return url


def export_child(url: str, kind: str, limit: int, out: Path) -> dict[str, Any]:
    """One export in this (fresh) process: seconds and the process's peak memory."""
    from caldec.service.bandits import export
    from caldec.service.core.db import make_engine, make_session_factory

    engine = make_engine(url)
    factory = make_session_factory(engine)
    shape = export.policy_shape(factory, "bench")
    start_mib = _peak_mib()
    start = time.perf_counter()
    count = 0
    if kind == "npz":
        from caldec.service.bandits.export_files import LogRange, write_npz

        count = write_npz(LogRange(factory, shape), out)
    else:
        with out.open("wb") as handle:
            for line in export.lines(factory, shape, kind, None, None):
                handle.write(line)
                count += 1
                if count >= limit:
                    break
    seconds = time.perf_counter() - start
    engine.dispose()
    return {
        "kind": kind,
        "rounds": count,
        "seconds": seconds,
        "rounds_per_second": count / seconds,
        "peak_mib": _peak_mib(),
        "peak_growth_mib": _peak_mib() - start_mib,
        "bytes": out.stat().st_size,
    }


def bench_export(n: int, seed: int, folder: Path) -> dict[str, Any]:
    """Each export in its own process, so that its peak memory is its own."""
    import subprocess

    start = time.perf_counter()
    url = make_database(folder / "export.db", n, seed)
    result: dict[str, Any] = {"rounds": n, "make_database_seconds": time.perf_counter() - start}
    for label, kind, limit in (
        ("dsjson_tenth", "dsjson", n // 10),
        ("dsjson_all", "dsjson", n),
        ("obp_all", "obp", n),
        ("obp_npz_all", "npz", n),
    ):
        out = folder / f"{label}.{'npz' if kind == 'npz' else 'jsonl'}"
        done = subprocess.run(
            [sys.executable, __file__, "--export-child", url, "--kind", kind,
             "--limit", str(limit), "--child-out", str(out)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        result[label] = json.loads(done.stdout.strip().splitlines()[-1])
        out.unlink()
        console.print(label, result[label])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=1_000_000)
    parser.add_argument("--candidate-rounds", type=int, default=20_000)
    parser.add_argument("--export-rounds", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    parser.add_argument("--export-child", help=argparse.SUPPRESS)
    parser.add_argument("--kind", default="dsjson", help=argparse.SUPPRESS)
    parser.add_argument("--limit", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--child-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.export_child:
        print(json.dumps(export_child(args.export_child, args.kind, args.limit, args.child_out)))
        return
    result: dict[str, Any] = {"version": __version__, "d": D, "k": K}
    console.print(f"estimators over {args.rounds} rounds ...")
    result["estimators"] = bench_estimators(args.rounds, args.seed)
    console.print(result["estimators"])
    console.print(f"a LinUCB candidate along {args.candidate_rounds} rounds ...")
    result["candidate"] = bench_candidate(args.candidate_rounds, args.seed)
    console.print(result["candidate"])
    with tempfile.TemporaryDirectory() as tmp:
        console.print(f"export of {args.export_rounds} decisions ...")
        result["export"] = bench_export(args.export_rounds, args.seed, Path(tmp))
    console.print(result["export"])
    est, exp = result["estimators"], result["export"]
    console.print(
        f"[bold]ope[/]: reward model {est['reward_model_seconds']:.1f} s + four estimators with "
        f"bootstrap {est['estimators_seconds']:.1f} s = {est['total_seconds']:.1f} s over "
        f"{est['rounds']} rounds (target <= 10 s); a learning LinUCB candidate plays "
        f"{result['candidate']['rounds_per_second']:.0f} rounds/s"
    )
    console.print(
        f"[bold]export[/]: dsjson {exp['dsjson_all']['seconds']:.1f} s for "
        f"{exp['dsjson_all']['rounds']} rounds (target <= 20 s); the process's peak memory "
        f"{exp['dsjson_tenth']['peak_mib']:.0f} MiB exporting a tenth, "
        f"{exp['dsjson_all']['peak_mib']:.0f} MiB exporting all; obp lines "
        f"{exp['obp_all']['seconds']:.1f} s, npz {exp['obp_npz_all']['seconds']:.1f} s "
        f"(peak {exp['obp_npz_all']['peak_mib']:.0f} MiB)"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ope.json").write_text(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    _ = orjson  # the export's encoder, imported here so its import time is not measured
    main()
