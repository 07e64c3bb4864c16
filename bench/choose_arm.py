"""Benchmark: the cost of one decision, in process and through a real uvicorn server.

1. In process, d=50, K=10: ``select`` + ``update`` per event for LinUCB and CalLinUCB (with a
   fitted recalibrator), beside a naive LinUCB that inverts ``A`` per request (MABWiser's
   ``np.linalg.inv`` pattern) as the peer.
2. Over HTTP: decisions/s and p50/p99 latency of ``POST /choose-arm`` (durably logged to SQLite
   with fsync per commit, and to PostgreSQL when ``--postgres URL`` is given), ``POST
   /webhooks/reward``, and the trivial ``GET /livez`` on the same server as the ceiling.

Usage: ``python bench/choose_arm.py [--events 3000] [--requests 2000] [--concurrency 8]
[--postgres postgresql+psycopg://postgres@127.0.0.1:5432/test] [--out bench/out]``.
Numbers go to stdout and ``OUT/choose_arm.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec import __version__  # noqa: E402
from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig  # noqa: E402
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig  # noqa: E402
from caldec.service.migrate import upgrade  # noqa: E402

console = Console()
D, K = 50, 10


class NaiveLinUCB:
    """The peer: inverts every A_a on every decision (MABWiser's pattern)."""

    def __init__(self, k: int, d: int, alpha: float = 1.0) -> None:
        self.alpha = alpha
        self.A = np.stack([np.eye(d)] * k)
        self.b = np.zeros((k, d))

    def select(self, x: np.ndarray) -> int:
        scores = []
        for a in range(self.A.shape[0]):
            a_inv = np.linalg.inv(self.A[a])
            theta = a_inv @ self.b[a]
            scores.append(x @ theta + self.alpha * np.sqrt(x @ a_inv @ x))
        return int(np.argmax(scores))

    def update(self, arm: int, x: np.ndarray, r: float) -> None:
        self.A[arm] += np.outer(x, x)
        self.b[arm] += r * x


def bench_in_process(n_events: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(K, D)) / np.sqrt(D)
    xs = rng.normal(size=(n_events, D))
    noise = rng.normal(size=n_events)
    cal = CalLinUCB(CalLinUCBConfig(n_arms=K, n_features=D))
    cal.fit_recalibration(rng.integers(0, K, 500), rng.beta(0.5, 0.5, 500))
    policies: dict[str, Any] = {
        "linucb (caldec)": LinUCB(LinUCBConfig(n_arms=K, n_features=D)),
        "callinucb (caldec, recalibrated)": cal,
        "naive inv per request (peer)": NaiveLinUCB(K, D),
    }
    rows = []
    for name, policy in policies.items():
        start = time.perf_counter()
        for i in track(range(n_events), description=f"in process: {name}", console=console):
            x = xs[i]
            arm = policy.select(x)
            arm = arm[0] if isinstance(arm, tuple) else arm
            policy.update(arm, x, float(x @ theta[arm] + 0.1 * noise[i]))
        seconds = time.perf_counter() - start
        rows.append({"case": name, "events": n_events, "us_per_event": 1e6 * seconds / n_events})
    return rows


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(url: str, port: int, log: Path) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "CALDEC_DATABASE_URL": url,
        "CALDEC_PORT": str(port),
        "CALDEC_LOG_LEVEL": "warning",
    }
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "caldec.cli.serve", "serve"],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"server did not start; see {log}")


def _load(base: str, n: int, concurrency: int, make_request: Any) -> dict[str, float]:
    latencies: list[float] = []
    lock = threading.Lock()
    counter = iter(range(n))
    errors = [0]

    def worker() -> None:
        with httpx.Client(base_url=base, timeout=30) as client:
            while True:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                t0 = time.perf_counter()
                ok = make_request(client, i)
                dt = time.perf_counter() - t0
                with lock:
                    latencies.append(dt)
                    errors[0] += 0 if ok else 1

    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    lat = np.array(latencies) * 1e3
    return {
        "requests": n,
        "per_second": n / wall,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "errors": errors[0],
    }


def bench_http(url: str, label: str, n: int, concurrency: int, seed: int) -> list[dict[str, Any]]:
    upgrade(url)
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = Path(tempfile.gettempdir()) / f"caldec-bench-{port}.log"
    proc = _start(url, port, log)
    rng = np.random.default_rng(seed)
    contexts = rng.normal(size=(n, D)).tolist()
    policy = f"bench-{uuid.uuid4().hex[:8]}"
    try:
        body = {
            "name": policy,
            "algorithm": "callinucb",
            "arms": [f"arm{i}" for i in range(K)],
            "n_features": D,
        }
        httpx.post(f"{base}/policies", json=body).raise_for_status()
        events: list[str | None] = [None] * n

        def choose(client: httpx.Client, i: int) -> bool:
            r = client.post("/choose-arm", json={"policy": policy, "context": contexts[i]})
            if r.status_code == 200:
                events[i] = r.json()["event_id"]
            return r.status_code == 200

        def reward(client: httpx.Client, i: int) -> bool:
            r = client.post("/webhooks/reward", json={"event_id": events[i], "reward": 1.0})
            return r.status_code == 200

        def livez(client: httpx.Client, i: int) -> bool:
            return client.get("/livez").status_code == 200

        rows = []
        for name, fn in (
            ("GET /livez (ceiling)", livez),
            ("POST /choose-arm", choose),
            ("POST /webhooks/reward", reward),
        ):
            console.print(f"[bold]{label}[/]: {name} x {n}, {concurrency} clients")
            rows.append({"database": label, "endpoint": name, **_load(base, n, concurrency, fn)})
        return rows
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def _scratch_postgres(server_url: str) -> tuple[str, Any]:
    name = f"caldec_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(server_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(server_url).set(database=name).render_as_string(hide_password=False), drop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--events", type=int, default=3000)
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--concurrency", type=int, default=8)
    parser.add_argument("--postgres", default=os.environ.get("CALDEC_TEST_POSTGRES_URL"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()

    in_process = bench_in_process(args.events, args.seed)
    table = Table(title=f"in process, d={D}, K={K}: select + update per event")
    table.add_column("case")
    table.add_column("us / event", justify="right")
    table.add_column("vs naive", justify="right")
    naive = in_process[-1]["us_per_event"]
    for row in in_process:
        table.add_row(
            row["case"], f"{row['us_per_event']:.1f}", f"{naive / row['us_per_event']:.1f}x"
        )
    console.print(table)

    http: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        http += bench_http(
            f"sqlite:///{tmp}/bench.db", "sqlite (FULL)", args.requests, args.concurrency, args.seed
        )
    if args.postgres:
        url, drop = _scratch_postgres(args.postgres)
        try:
            http += bench_http(url, "postgresql", args.requests, args.concurrency, args.seed)
        finally:
            drop()
    table = Table(title=f"through uvicorn (1 worker), {args.concurrency} concurrent clients")
    for column in ("database", "endpoint", "req/s", "p50 ms", "p99 ms", "errors"):
        table.add_column(
            column, justify="right" if column not in ("database", "endpoint") else "left"
        )
    for row in http:
        table.add_row(
            row["database"],
            row["endpoint"],
            f"{row['per_second']:.0f}",
            f"{row['p50_ms']:.1f}",
            f"{row['p99_ms']:.1f}",
            str(row["errors"]),
        )
    console.print(table)

    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "choose_arm",
        "version": __version__,
        "d": D,
        "k": K,
        "in_process": in_process,
        "http": http,
        "parameters": vars(args) | {"out": str(args.out)},
    }
    (args.out / "choose_arm.json").write_text(json.dumps(result, indent=2, default=str))
    console.print(f"wrote {args.out / 'choose_arm.json'}")


if __name__ == "__main__":
    main()
