"""A small HTTP/1.1 load generator on asyncio streams, run as its own process by ``load.py``.

Two modes:
- ``max`` (closed loop): ``--connections`` keep-alive connections, each sending its next request
  as soon as the last answer arrived: the throughput ceiling.
- ``rate`` (open loop): requests start on a fixed schedule (``--rate`` per second) whatever the
  server does, and latency is measured from the scheduled start, so queueing behind a slow
  answer counts (no coordinated omission).

Requests are pre-encoded bytes (a pool of bodies), so the generator spends its CPU on sockets,
not on JSON. Prints one JSON object: counts, errors, latency percentiles, and per-second series.

Usage: ``python bench/loadgen.py --host 127.0.0.1 --port 8000 --path /choose-arm
--bodies FILE.jsonl --mode max|rate [--rate R] --duration S [--warmup S] [--connections C]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Tally:
    started: float
    warmup: float
    latencies: list[float] = field(default_factory=list)
    errors: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    per_second: dict[int, list[float]] = field(default_factory=dict)
    errors_per_second: dict[int, int] = field(default_factory=dict)

    answered_total: int = 0  # 200s including the warm-up

    def record(self, begun: float, done: float, status: int | None) -> None:
        if status == 200:
            self.answered_total += 1
        if begun - self.started < self.warmup:
            return
        second = int(done - self.started - self.warmup)
        key = str(status) if status is not None else "connection_error"
        self.statuses[key] = self.statuses.get(key, 0) + 1
        if status != 200:
            self.errors += 1
            self.errors_per_second[second] = self.errors_per_second.get(second, 0) + 1
            return
        latency = done - begun
        self.latencies.append(latency)
        self.per_second.setdefault(second, []).append(latency)


def build_requests(host: str, port: int, path: str, bodies: list[bytes]) -> list[bytes]:
    head = f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
    return [(head + f"Content-Length: {len(b)}\r\n\r\n").encode() + b for b in bodies]


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, host: str, port: int) -> Connection:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer)

    async def exchange(self, request: bytes) -> int:
        """Send one request, read its whole answer; returns the status code."""
        self.writer.write(request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n"):
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        if length:
            await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        self.writer.close()


async def run_max(args: argparse.Namespace, requests: list[bytes], tally: Tally) -> None:
    end = tally.started + args.warmup + args.duration

    async def client(k: int) -> None:
        conn = await Connection.open(args.host, args.port)
        i = k
        while time.perf_counter() < end:
            begun = time.perf_counter()
            try:
                status: int | None = await conn.exchange(requests[i % len(requests)])
            except (OSError, asyncio.IncompleteReadError, ValueError):
                status = None
                conn.close()
                await asyncio.sleep(0.01)
                conn = await Connection.open(args.host, args.port)
            tally.record(begun, time.perf_counter(), status)
            i += args.connections
        conn.close()

    await asyncio.gather(*(client(k) for k in range(args.connections)))


async def run_rate(args: argparse.Namespace, requests: list[bytes], tally: Tally) -> None:
    idle: asyncio.Queue[Connection] = asyncio.Queue()
    opened = 0
    total = int(args.rate * (args.warmup + args.duration))
    interval = 1.0 / args.rate
    tasks: set[asyncio.Task[None]] = set()

    async def one(i: int, scheduled: float) -> None:
        nonlocal opened
        if idle.empty() and opened < args.connections:
            opened += 1
            conn = await Connection.open(args.host, args.port)
        else:
            conn = await idle.get()
        try:
            status: int | None = await conn.exchange(requests[i % len(requests)])
            idle.put_nowait(conn)
        except (OSError, asyncio.IncompleteReadError, ValueError):
            status = None
            conn.close()
            opened -= 1
        tally.record(scheduled, time.perf_counter(), status)

    for i in range(total):
        scheduled = tally.started + i * interval
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        task = asyncio.create_task(one(i, scheduled))
        tasks.add(task)
        task.add_done_callback(tasks.discard)
    if tasks:
        await asyncio.gather(*tasks)
    while not idle.empty():
        idle.get_nowait().close()


def summary(tally: Tally, args: argparse.Namespace) -> dict[str, Any]:
    lat = np.asarray(tally.latencies) * 1000.0
    n_ok = int(lat.size)
    total = n_ok + tally.errors
    seconds = sorted(set(tally.per_second) | set(tally.errors_per_second))
    series = [
        {
            "second": s,
            "ok": len(tally.per_second.get(s, [])),
            "errors": tally.errors_per_second.get(s, 0),
            "p50_ms": float(np.percentile(np.asarray(tally.per_second[s]) * 1000, 50))
            if tally.per_second.get(s)
            else None,
            "p99_ms": float(np.percentile(np.asarray(tally.per_second[s]) * 1000, 99))
            if tally.per_second.get(s)
            else None,
        }
        for s in seconds
        if s < args.duration
    ]

    def pct(q: float) -> float | None:
        return float(np.percentile(lat, q)) if n_ok else None

    return {
        "mode": args.mode,
        "path": args.path,
        "target_rate": args.rate if args.mode == "rate" else None,
        "connections": args.connections,
        "duration_s": args.duration,
        "requests": total,
        "answered_including_warmup": tally.answered_total,
        "ok": n_ok,
        "errors": tally.errors,
        "error_rate": tally.errors / total if total else 0.0,
        "statuses": tally.statuses,
        "throughput_per_s": n_ok / args.duration,
        "p50_ms": pct(50),
        "p90_ms": pct(90),
        "p99_ms": pct(99),
        "p999_ms": pct(99.9),
        "max_ms": float(lat.max()) if n_ok else None,
        "series": series,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--path", required=True)
    parser.add_argument("--bodies", type=Path, required=True, help="one JSON body per line")
    parser.add_argument("--mode", choices=["max", "rate"], required=True)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--connections", type=int, default=32)
    args = parser.parse_args()
    bodies = [line.encode() for line in args.bodies.read_text().splitlines() if line.strip()]
    requests = build_requests(args.host, args.port, args.path, bodies)
    tally = Tally(started=time.perf_counter(), warmup=args.warmup)
    runner = run_max if args.mode == "max" else run_rate
    asyncio.run(runner(args, requests, tally))
    json.dump(summary(tally, args), sys.stdout)


if __name__ == "__main__":
    main()
