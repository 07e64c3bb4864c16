"""Benchmark: ``caldec import`` of a dsjson log, at two sizes, to show its memory is flat.

For each size (``--small``, default 100,000 rounds, then ``--rounds``, default 1,000,000) a
seeded dsjson file is written (3 arms, 4 shared features, an epsilon-greedy logging policy
with its probabilities, in the shape ``caldec export`` writes), a fresh SQLite database is
migrated, and ``caldec import --create`` runs in a child process, the real command
(``caldec.cli.main.app``). Reported per size: the import's wall seconds, how long its write
transaction held the database (``write_seconds``), and the child's peak resident memory
(``VmHWM`` of ``/proc/self/status``, the RSS high-water mark; like ``ru_maxrss`` but not
inherited across ``fork``), beside its resident memory just before the import started (the
interpreter and the libraries). Flat memory: the two peaks are about the same.

Usage: ``python bench/import_rounds.py [--rounds 1000000] [--small 100000] [--seed 0]
[--keep DIR]``. One JSON object per size on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ARMS = ["a", "b", "c"]
THETA = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, -0.2], [0.3, 0.3, 0.3, 0.0]])
EPSILON = 0.3
BLOCK = 50_000


def write_log(path: Path, rounds: int, seed: int) -> None:
    """``rounds`` dsjson lines: the logged arm epsilon-greedy on ``THETA``, its probability
    and every arm's, reward ``THETA[arm] x + N(0, 0.1)``."""
    rng = np.random.default_rng(seed)
    k = len(ARMS)
    multi = [{"arm": {a: 1}} for a in ARMS]
    with path.open("wb") as out:
        for start in range(0, rounds, BLOCK):
            n = min(BLOCK, rounds - start)
            x = rng.normal(size=(n, 4)).round(4)
            greedy = np.argmax(x @ THETA.T, axis=1)
            explore = rng.random(n) < EPSILON
            arm = np.where(explore, rng.integers(0, k, size=n), greedy)
            probs = np.full((n, k), EPSILON / k)
            probs[np.arange(n), greedy] += 1 - EPSILON
            reward = np.einsum("ij,ij->i", x, THETA[arm]) + rng.normal(scale=0.1, size=n)
            lines = []
            for i in range(n):
                chosen = int(arm[i])
                ids = [chosen + 1, *(j + 1 for j in range(k) if j != chosen)]
                lines.append(
                    orjson.dumps(
                        {
                            "_label_cost": -float(reward[i]),
                            "_label_probability": float(probs[i, chosen]),
                            "_label_Action": chosen + 1,
                            "_labelIndex": 0,
                            "EventId": f"ev-{start + i}",
                            "a": ids,
                            "c": {
                                "x": {f"f{j}": float(x[i, j]) for j in range(4)},
                                "_multi": [multi[j - 1] for j in ids],
                            },
                            "p": [float(probs[i, j - 1]) for j in ids],
                        }
                    )
                )
            out.write(b"\n".join(lines) + b"\n")


def _memory_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def child(url: str, log: str) -> None:
    """Run ``caldec import`` in this process and print its result with the memory figures."""
    os.environ["CALDEC_DATABASE_URL"] = url
    from caldec.cli.main import app  # the libraries the command loads, before the baseline
    from caldec.service.bandits import importer  # noqa: F401

    before = _memory_mib("VmRSS")
    started = time.perf_counter()
    args = ["import", "--log", log, "--format", "dsjson", "--policy", "bench", "--create"]
    try:
        app(args, standalone_mode=False)
    finally:
        seconds = time.perf_counter() - started
        print(
            json.dumps(
                {"seconds": seconds, "rss_before_mib": before, "peak_rss_mib": _memory_mib("VmHWM")}
            ),
            file=sys.stderr,
        )


def run(rounds: int, seed: int, folder: Path) -> dict[str, Any]:
    from sqlalchemy import create_engine, text

    from caldec.service.migrate import upgrade

    log = folder / f"log-{rounds}.jsonl"
    db = folder / f"import-{rounds}.db"
    for leftover in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        leftover.unlink(missing_ok=True)
    began = time.perf_counter()
    write_log(log, rounds, seed)
    generated = time.perf_counter() - began
    url = f"sqlite:///{db}"
    upgrade(url)
    done = subprocess.run(
        [sys.executable, __file__, "--child", url, str(log)],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
    )
    if done.returncode != 0:
        raise SystemExit(f"the import failed ({done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    measured = json.loads(done.stderr.strip().splitlines()[-1])
    engine = create_engine(url)
    with engine.connect() as conn:
        counts = {
            table: int(conn.execute(text(f"SELECT count(*) FROM {table}")).scalar() or 0)
            for table in ("decisions", "rewards")
        }
    engine.dispose()
    if counts != {"decisions": rounds, "rewards": rounds}:
        raise SystemExit(f"expected {rounds} decisions and rewards, found {counts}")
    return {
        "rounds": rounds,
        "file_mib": round(log.stat().st_size / 2**20, 1),
        "generate_seconds": round(generated, 1),
        "import_seconds": round(measured["seconds"], 1),
        "write_seconds": round(result["write_seconds"], 2),
        "rss_before_mib": round(measured["rss_before_mib"], 1),
        "peak_rss_mib": round(measured["peak_rss_mib"], 1),
        "rounds_per_second": round(rounds / measured["seconds"]),
        "model_version": result["model_version"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=1_000_000)
    parser.add_argument("--small", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, default=None, help="folder for the files (kept)")
    parser.add_argument("--child", nargs=2, metavar=("URL", "LOG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    sizes = [n for n in (args.small, args.rounds) if n > 0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for rounds in sizes:
            print(json.dumps(run(rounds, args.seed, folder)), flush=True)  # noqa: T201
            if args.keep is None:
                for path in folder.iterdir():
                    path.unlink()


if __name__ == "__main__":
    main()
