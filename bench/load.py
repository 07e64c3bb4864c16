"""Load benchmark: sustained ``POST /choose-arm`` against ``caldec serve --workers N``.

For each database (SQLite file with fsync per commit, PostgreSQL) and each worker count, on a
fresh database with one CalLinUCB policy of 10 arms and 50 features:

1. ceiling: ``POST /bench/parse`` (the same JSON body, parsed by the same pydantic model, no
   work) at the maximum rate (closed loop, ``--connections`` keep-alive connections);
2. ``POST /choose-arm`` at the maximum rate, every decision durably logged before its answer;
3. ``POST /bench/parse`` and ``POST /choose-arm`` at a fixed rate of half choose-arm's maximum
   (open loop: latency counted from each request's scheduled start).

The two maximum-rate phases alternate for ``--rounds`` rounds of ``--duration`` seconds (this
machine's speed drifts over minutes, so a ratio of back-to-back means is fairer), then the fixed
rate phases run ``--duration`` seconds each; the load comes from ``bench/loadgen.py``, a separate
process. Reported: decisions/s, the ratio to the ceiling, p50/p99 latency, the error
rate, and the server's memory (RSS of all its processes) sampled every second.
Targets (issue 6): choose-arm >= 70% of the ceiling's throughput; p99 < 25 ms at half the max.

Usage: ``python bench/load.py [--databases sqlite,postgres] [--workers 1,2] [--duration 60]
[--rounds 2] [--connections 32] [--postgres URL] [--out docs/load]``. Writes ``OUT/results.json``,
``OUT/results.md``, ``OUT/throughput.png`` and ``OUT/memory.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from choose_arm import _free_port, _scratch_postgres  # noqa: E402
from load_report import mean_max, plots, table, verdicts  # noqa: E402

from caldec import __version__  # noqa: E402
from caldec.service.migrate import upgrade  # noqa: E402

console = Console()
ARMS, FEATURES = 10, 50


def _bodies(path: Path, seed: int, n: int = 512) -> None:
    rng = np.random.default_rng(seed)
    with path.open("w") as out:
        for _ in range(n):
            context = np.round(rng.normal(size=FEATURES), 6).tolist()
            out.write(json.dumps({"policy": "load", "context": context}) + "\n")


class Server:
    """``caldec serve --workers N`` in its own process group, with RSS sampled every second."""

    def __init__(self, url: str, workers: int, log: Path, log_level: str) -> None:
        self.port = _free_port()
        env = {
            **os.environ,
            "CALDEC_DATABASE_URL": url,
            "CALDEC_PORT": str(self.port),
            "CALDEC_LOG_LEVEL": log_level,
            "CALDEC_BENCH_ENDPOINTS": "true",
        }
        env.pop("PROMETHEUS_MULTIPROC_DIR", None)
        with log.open("ab") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "caldec.cli.serve", "serve", "--workers", str(workers)],
                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
        self.memory: list[dict[str, float]] = []
        self._stop = threading.Event()
        deadline = time.monotonic() + 120
        base = f"http://127.0.0.1:{self.port}"
        while True:
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start: {log.read_text()[-2000:]}")
            time.sleep(0.2)
        time.sleep(1.0 if workers == 1 else 3.0)  # let every worker finish starting
        self.started = time.monotonic()
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()

    def rss_mb(self) -> float:
        total = 0
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                if os.getpgid(int(entry.name)) != self.proc.pid:
                    continue
                for line in (entry / "status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
            except (OSError, ValueError):
                continue
        return total / 1024.0

    def _sample(self) -> None:
        while not self._stop.wait(1.0):
            self.memory.append({"t": time.monotonic() - self.started, "rss_mb": self.rss_mb()})

    def stop(self) -> None:
        self._stop.set()
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=30)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)


def _loadgen(
    port: int,
    path: str,
    bodies: Path,
    mode: str,
    args: argparse.Namespace,
    rate: float,
    duration: float,
) -> dict[str, Any]:
    command = [
        sys.executable, str(ROOT / "bench" / "loadgen.py"), "--port", str(port), "--path", path,
        "--bodies", str(bodies), "--mode", mode, "--rate", f"{rate:.3f}",
        "--duration", str(duration), "--warmup", str(args.warmup),
        "--connections", str(args.connections),
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def _create_policy(port: int) -> None:
    body = {
        "name": "load", "algorithm": "callinucb", "arms": [f"arm{i}" for i in range(ARMS)],
        "n_features": FEATURES,
    }  # fmt: skip
    response = httpx.post(f"http://127.0.0.1:{port}/policies", json=body, timeout=30)
    response.raise_for_status()


def _warm_policy(port: int, seed: int, n: int = 600) -> int:
    """Teach the policy ``n`` rewards first (a fresh policy ties every arm, and a real one has
    a recalibrator); returns the decisions this made."""
    rng = np.random.default_rng(seed + 1)
    theta = rng.normal(size=(ARMS, FEATURES)) / np.sqrt(FEATURES)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
        for _ in range(n):
            x = rng.normal(size=FEATURES)
            chosen = client.post("/choose-arm", json={"policy": "load", "context": x.tolist()})
            chosen.raise_for_status()
            body = chosen.json()
            arm = int(body["arm"].removeprefix("arm"))
            value = float(x @ theta[arm] + 0.1 * rng.normal())
            client.post(
                "/webhooks/reward", json={"event_id": body["event_id"], "reward": value}
            ).raise_for_status()
    return n


def _decisions_logged(url: str) -> int:
    from sqlalchemy import create_engine, func, select

    from caldec.service.bandits.tables import DecisionRow

    engine = create_engine(url)
    with engine.connect() as conn:
        n = int(conn.scalar(select(func.count()).select_from(DecisionRow)) or 0)
    engine.dispose()
    return n


def run_config(
    database: str, url: str, workers: int, args: argparse.Namespace, scratch: Path, progress: Any
) -> list[dict[str, Any]]:
    upgrade(url)
    bodies = scratch / "bodies.jsonl"
    _bodies(bodies, args.seed)
    started = time.perf_counter()
    server = Server(url, workers, scratch / f"server-{database}-{workers}.log", args.log_level)
    runs: list[dict[str, Any]] = []
    try:
        _create_policy(server.port)
        warm = _warm_policy(server.port, args.seed)
        time.sleep(3.0)  # a refit and the published version reach every worker
        # ceiling and maximum alternate (this machine's speed drifts), then the fixed rate
        phases = [("ceiling", "/bench/parse", "max"), ("choose-arm", "/choose-arm", "max")]
        plan = [(*phase, k) for k in range(args.rounds) for phase in phases]
        # the same fixed rate on the ceiling too: this machine's own stalls (steal time) show
        # up there, so the two p99s can be told apart
        plan += [("ceiling", "/bench/parse", "rate", 0), ("choose-arm", "/choose-arm", "rate", 0)]
        for phase, path, mode, round_ in plan:
            label = f"{database} x{workers}: {phase} {mode} ({round_ + 1})"
            task = progress.add_task(label, total=None)
            mem_from = len(server.memory)
            rate = 0.5 * mean_max(runs, "choose-arm") if mode == "rate" else 1.0
            duration = args.duration
            result = _loadgen(server.port, path, bodies, mode, args, rate, duration)
            progress.remove_task(task)
            memory = server.memory[mem_from:]
            runs.append(
                {
                    "database": database,
                    "workers": workers,
                    "phase": phase,
                    "round": round_,
                    **result,
                    "rss_mb_start": memory[0]["rss_mb"] if memory else None,
                    "rss_mb_end": memory[-1]["rss_mb"] if memory else None,
                    "rss_mb_max": max(m["rss_mb"] for m in memory) if memory else None,
                    "memory": memory,
                }
            )
        logged = _decisions_logged(url)
    finally:
        server.stop()
    wall = time.perf_counter() - started
    answered = warm + sum(
        r["answered_including_warmup"] for r in runs if r["phase"] == "choose-arm"
    )
    for run in runs:
        run.update(
            wall_seconds=round(wall, 1),
            version=__version__,
            params={
                "arms": ARMS,
                "features": FEATURES,
                "policy": "callinucb",
                "connections": args.connections,
                "warmup_s": args.warmup,
                "seed": args.seed,
                "log_level": args.log_level,
                "sqlite_synchronous": "FULL" if database == "sqlite" else None,
            },  # fmt: skip
            decisions_logged=logged,
            decisions_answered=answered,
        )
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--databases", default="sqlite,postgres")
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per phase")
    parser.add_argument("--rounds", type=int, default=2, help="ceiling/max alternations")
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--connections", type=int, default=32)
    parser.add_argument("--log-level", default="warning", help="the server's CALDEC_LOG_LEVEL")
    parser.add_argument("--postgres", default=os.environ.get("CALDEC_TEST_POSTGRES_URL"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "load")
    parser.add_argument(
        "--plot-only", action="store_true", help="redraw the plots from OUT/results.json"
    )
    args = parser.parse_args()
    if args.plot_only:
        plots(json.loads((args.out / "results.json").read_text()), args.out)
        return
    databases = [d.strip() for d in args.databases.split(",") if d.strip()]
    workers = [int(w) for w in args.workers.split(",") if w.strip()]
    if "postgres" in databases and not args.postgres:
        parser.error("--postgres URL (or CALDEC_TEST_POSTGRES_URL) is needed for postgres")
    args.out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    with Progress(console=console, transient=True) as progress:
        for database in databases:
            for n in workers:
                with tempfile.TemporaryDirectory(prefix="caldec-load-") as tmp:
                    scratch = Path(tmp)
                    if database == "sqlite":
                        runs += run_config(
                            database, f"sqlite:///{scratch / 'load.db'}", n, args, scratch,
                            progress,
                        )  # fmt: skip
                    else:
                        url, drop = _scratch_postgres(args.postgres)
                        try:
                            runs += run_config(database, url, n, args, scratch, progress)
                        finally:
                            drop()
                console.print("\n".join(table(runs)[-3:]))
    (args.out / "results.json").write_text(json.dumps(runs, indent=1))
    lines = [
        f"# Load: POST /choose-arm, {ARMS} arms x {FEATURES} features, durable logging",
        "",
        f"{args.duration:.0f} s per phase ({args.rounds} rounds of ceiling then choose-arm at the "
        f"maximum, then both at half choose-arm's maximum), each after {args.warmup:.0f} s "
        f"warm-up; {args.connections} connections; caldec {__version__}.",
        "",
        *table(runs),
        "",
        *verdicts(runs),
        "",
    ]
    (args.out / "results.md").write_text("\n".join(lines))
    plots(runs, args.out)
    console.print("\n".join(lines))
    console.print(f"wrote {args.out}/results.json, results.md, throughput.png, memory.png")


if __name__ == "__main__":
    main()
