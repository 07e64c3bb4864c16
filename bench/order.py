"""Benchmark inventory ordering with the paper's planner settings through a real uvicorn server.

1. One store-day of ``--items`` items (100 by default), 5,000 sequences x 5 days x 300 demand
   samples: ``POST /orders`` once per day (``--batches`` days: p50/p99), against the same work
   as ``--items`` sequential ``POST /order`` calls (the ratio, measured in the same run), beside
   ``GET /livez``.
2. With ``--table2``: the full Table 2 for one seed through HTTP (``--items`` items, the 92 test
   days, the three planners): wall time per planner and in all.

Needs Favorita-shaped files and a trained artifact:
``caldec inventory synth --out data/favorita && caldec inventory train --data data/favorita``.

Usage: ``python bench/order.py --data data/favorita --model artifacts/demand-v1.npz
[--items 100] [--batches 20] [--table2] [--out bench/out]``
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
from typing import Any

import httpx
import numpy as np
import pandas as pd
from rich.console import Console

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec import __version__  # noqa: E402
from caldec.experiments.inventory.replay import HISTORY_DAYS, progress_bar, replay_planner  # noqa: E402
from caldec.models.datasets.favorita import TEST_START, load_favorita  # noqa: E402
from caldec.models.inventory.replenishment import PAPER_RULES  # noqa: E402
from caldec.service.migrate import upgrade  # noqa: E402

console = Console()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stats(values: list[float]) -> dict[str, float]:
    return {
        "p50_ms": float(np.percentile(values, 50) * 1e3),
        "p99_ms": float(np.percentile(values, 99) * 1e3),
        "n": len(values),
    }


def _item(panel: Any, k: int, day: int, event_id: str) -> dict[str, Any]:
    return {
        "item": str(panel.items[k]),
        "inventory": [2, 1, 3],
        "history": panel.demand[day - HISTORY_DAYS : day, k].tolist(),
        "event_id": event_id,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "favorita")
    parser.add_argument("--model", type=Path, default=ROOT / "artifacts" / "demand-v1.npz")
    parser.add_argument("--items", type=int, default=100)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--table2", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    panel = load_favorita(args.data, n_items=max(args.items, 1))
    result: dict[str, Any] = {"benchmark": "order", "version": __version__, "items": args.items}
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
        proc = subprocess.Popen(
            [sys.executable, "-m", "caldec.cli.serve", "serve"], cwd=ROOT, env=env
        )
        base = f"http://127.0.0.1:{port}"
        try:
            for _ in range(600):
                try:
                    if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            first = int(np.flatnonzero(panel.dates == pd.Timestamp(TEST_START))[0])
            latency: dict[str, list[float]] = {"livez": [], "orders": [], "order_x_items": []}
            n = len(panel.items)
            with httpx.Client(base_url=base, timeout=600) as client:
                warm = [_item(panel, k, first, f"warm-{k}") for k in range(n)]
                client.post("/orders", json={"date": str(panel.dates[first].date()),
                                             "items": warm}).raise_for_status()  # fmt: skip
                for b in range(args.batches):
                    day = first + b % 90
                    date = str(panel.dates[day].date())
                    t0 = time.perf_counter()
                    client.get("/livez")
                    latency["livez"].append(time.perf_counter() - t0)
                    items = [_item(panel, k, day, f"b{b}-{k}") for k in range(n)]
                    t0 = time.perf_counter()
                    client.post("/orders", json={"date": date, "items": items}).raise_for_status()
                    latency["orders"].append(time.perf_counter() - t0)
                for b in range(max(1, args.batches // 5)):  # the same work, one item a call
                    day = first + b % 90
                    date = str(panel.dates[day].date())
                    t0 = time.perf_counter()
                    for k in range(n):
                        body = {**_item(panel, k, day, f"s{b}-{k}"), "date": date}
                        client.post("/order", json=body).raise_for_status()
                    latency["order_x_items"].append(time.perf_counter() - t0)
            stats = {name: _stats(v) for name, v in latency.items()}
            ratio = stats["order_x_items"]["p50_ms"] / stats["orders"]["p50_ms"]
            console.print(f"{n} items, paper settings: {json.dumps(stats)}")
            console.print(f"POST /orders is {ratio:.1f}x faster than {n} sequential POST /order")
            result.update({"latency": stats, "speedup": ratio})
            if args.table2:
                runs = []
                with progress_bar(console) as progress:
                    for planner in ("calibrated", "uncalibrated", "heuristic"):
                        row = replay_planner(base, panel, planner, 0, PAPER_RULES, "bench-t2", 2,
                                             progress)  # fmt: skip
                        runs.append({"planner": planner, "wall_seconds": row["wall_seconds"],
                                     "metrics": row["metrics"]})  # fmt: skip
                total = sum(r["wall_seconds"] for r in runs)
                console.print(
                    f"Table 2, one seed, {n} items x {row['days']} days x 3 planners through "
                    f"HTTP: {total:.0f} s ("
                    + ", ".join(f"{r['planner']} {r['wall_seconds']:.0f} s" for r in runs)
                    + ")"
                )
                result["table2"] = {"wall_seconds": total, "runs": runs}
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "order.json").write_text(json.dumps(result, indent=2))
    console.print(f"wrote {args.out / 'order.json'}")


if __name__ == "__main__":
    main()
