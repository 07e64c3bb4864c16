"""Benchmark ``POST /order`` with the paper's planner settings through a real uvicorn server.

1. ``--requests`` sequential calibrated orders (5,000 sequences x 5 days x 300 demand samples):
   p50/p99 latency, beside ``GET /livez`` on the same server.
2. The wall time of a full replay of the test period for ``--replay-items`` items (100 by
   default) with one planner, through ``caldec replay inventory``'s client.

Needs Favorita-shaped files and a trained artifact:
``caldec inventory synth --out data/favorita && caldec inventory train --data data/favorita``.

Usage: ``python bench/order.py --data data/favorita --model artifacts/demand-v1.npz
[--requests 200] [--replay-items 100] [--replay-planner calibrated] [--out bench/out]``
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
import time
from pathlib import Path

import httpx
import numpy as np
import pandas as pd
from rich.console import Console

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.inventory.replay import HISTORY_DAYS, progress_bar, replay_planner  # noqa: E402
from models import __version__  # noqa: E402
from models.datasets.favorita import TEST_START, load_favorita  # noqa: E402
from service.migrate import upgrade  # noqa: E402

console = Console()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "favorita")
    parser.add_argument("--model", type=Path, default=ROOT / "artifacts" / "demand-v1.npz")
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--replay-items", type=int, default=100)
    parser.add_argument("--replay-planner", default="calibrated")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    panel = load_favorita(args.data, n_items=max(args.replay_items, 1))
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/order.db"
        upgrade(url)
        port = _free_port()
        env = {
            **os.environ,
            "CALDEC_DATABASE_URL": url,
            "CALDEC_PORT": str(port),
            "CALDEC_INVENTORY_MODEL": str(args.model),
            "CALDEC_LOG_LEVEL": "warning",
        }
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env=env)
        base = f"http://127.0.0.1:{port}"
        try:
            for _ in range(600):
                try:
                    if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            day = int(np.flatnonzero(panel.dates == pd.Timestamp(TEST_START))[0])
            latency: dict[str, list[float]] = {"livez": [], "order": []}
            with httpx.Client(base_url=base, timeout=60) as client:
                for i in range(args.requests):
                    t0 = time.perf_counter()
                    client.get("/livez")
                    latency["livez"].append(time.perf_counter() - t0)
                    item = i % len(panel.items)
                    body = {
                        "item": str(panel.items[item]),
                        "date": str(panel.dates[day].date()),
                        "inventory": [2, 1, 3],
                        "planner": "calibrated",
                        "history": panel.demand[day - HISTORY_DAYS : day, item].tolist(),
                        "event_id": f"bench-{i}",
                    }
                    t0 = time.perf_counter()
                    response = client.post("/order", json=body)
                    latency["order"].append(time.perf_counter() - t0)
                    response.raise_for_status()
            stats = {
                name: {
                    "p50_ms": float(np.percentile(v, 50) * 1e3),
                    "p99_ms": float(np.percentile(v, 99) * 1e3),
                }
                for name, v in latency.items()
            }
            console.print(f"sequential, paper settings: {stats}")
            with progress_bar(console) as progress:
                replay = replay_planner(
                    base, panel, args.replay_planner, 0, 3, "bench", 2, progress
                )
            console.print(
                f"full replay of {replay['items']} items x {replay['days']} days "
                f"({args.replay_planner}): {replay['wall_seconds']:.0f} s"
            )
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "order",
        "version": __version__,
        "latency": stats,
        "replay": {
            "items": replay["items"],
            "days": replay["days"],
            "planner": args.replay_planner,
            "wall_seconds": replay["wall_seconds"],
            "metrics": replay["metrics"],
        },
    }
    (args.out / "order.json").write_text(json.dumps(result, indent=2))
    console.print(f"wrote {args.out / 'order.json'}")


if __name__ == "__main__":
    main()
