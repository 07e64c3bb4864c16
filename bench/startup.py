"""Benchmark: how long ``caldec serve`` takes to answer, and what it imports.

For each of ``--runs`` starts: a fresh migrated SQLite database with the two demo bandit
policies (no demand model), ``caldec serve`` spawned, and the seconds until ``GET /healthz``
answers 200 (target: at most 3 s). Also the import time of ``service.app`` alone in a fresh
interpreter, and which heavy libraries that import pulls in (torch, gymnasium and ray should
not be among them).

Usage: ``python bench/startup.py [--runs 5]``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "gymnasium", "ray", "mujoco", "sklearn", "pandas", "scipy", "numba")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve_once(url: str) -> float:
    port = _port()
    env = {**os.environ, "CALDEC_DATABASE_URL": url, "CALDEC_PORT": str(port),
           "CALDEC_LOG_LEVEL": "warning"}  # fmt: skip
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "caldec.cli.serve", "serve"], cwd=ROOT, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=0.5).status_code == 200:
                    return time.perf_counter() - start
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.perf_counter() - start > 120:
                raise RuntimeError("the server did not start")
            time.sleep(0.02)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def import_once() -> tuple[float, list[str]]:
    code = (
        "import sys, time, json; t = time.perf_counter(); import caldec.service.app; "
        f"print(json.dumps([time.perf_counter() - t, [m for m in {HEAVY!r} if m in sys.modules]]))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    seconds, loaded = json.loads(out.stdout.strip().splitlines()[-1])
    return float(seconds), list(loaded)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="caldec-startup-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'caldec.db'}"
        env = {**os.environ, "CALDEC_DATABASE_URL": url}
        for command in ("migrate", "seed"):
            subprocess.run([sys.executable, "-m", "caldec.cli.serve", command], cwd=ROOT, env=env,
                           check=True, capture_output=True)  # fmt: skip
        starts = [serve_once(url) for _ in range(args.runs)]
    imports = [import_once() for _ in range(args.runs)]
    result = {
        "serve_to_healthz_s": {
            "median": statistics.median(starts),
            "min": min(starts),
            "runs": starts,
        },  # fmt: skip
        "import_service_app_s": statistics.median(s for s, _ in imports),
        "heavy_modules_imported": imports[0][1],
        "target_s": 3.0,
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
