"""Benchmark: ``pip install .`` without extras gives a working bandit service, how big, how fast.

In a fresh virtual environment (``--python``, default this interpreter): ``pip install`` of
this checkout with no extras, then its size on disk (target: at most 400 MB), a check that
site-packages has no top-level ``models``, ``service``, ``cli``, ``experiments`` or
``migrations``, and a real session against its own ``caldec serve``: the seconds to the first
200 from ``/healthz``, a CalLinUCB policy with Thompson exploration, 200 decisions and rewards
through ``caldec.client``, a refit, and ``POST /order`` answering 501 (the inventory extra is
not installed). Prints JSON; exits 1 when a check fails.

Usage: ``python bench/light_install.py [--python python3.12] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OLD_NAMES = ("models", "service", "cli", "experiments", "migrations")
SESSION = r"""
import json, sys
import numpy as np
from caldec.client import Client
base = sys.argv[1]
with Client(base) as c:
    c.create_policy("light", "callinucb", ["a", "b", "c"], 4, exploration="thompson",
                    min_calibration_points=30)
    rng = np.random.default_rng(0)
    for t in range(200):
        x = rng.normal(size=4).tolist()
        d = c.choose_arm("light", x)
        c.reward(d.event_id, float(rng.normal(1.0 if d.arm == "a" else 0.0)))
    refit = c.refit("light")
    policy = c.get_policy("light")
print(json.dumps({"decisions": policy["counts"]["decisions"], "refit_accepted": refit["accepted"],
                  "model_version": policy["model_version"]}))
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _mb(path: Path) -> float:
    total = sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())
    return round(total / 2**20, 1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--python", default=sys.executable)
    parser.add_argument("--keep", type=Path, default=None, help="build the venv here and keep it")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="caldec-light-"))
    venv = work / "venv"
    try:
        subprocess.run([args.python, "-m", "venv", str(venv)], check=True)
        py = venv / "bin" / "python"
        started = time.perf_counter()
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(ROOT)], check=True,
                       stderr=subprocess.DEVNULL)  # fmt: skip
        install_s = time.perf_counter() - started
        site = Path(subprocess.run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
        leaked = [name for name in OLD_NAMES if (site / name).exists()]
        result: dict[str, object] = {
            "python": subprocess.run(
                [str(py), "--version"], capture_output=True, text=True
            ).stdout.strip(),  # fmt: skip
            "install_s": round(install_s, 1),
            "venv_mb": _mb(venv),
            "target_mb": 400,
            "top_level_old_names": leaked,
        }
        db = work / "light.db"
        port = _port()
        env = {**os.environ, "CALDEC_DATABASE_URL": f"sqlite:///{db}", "CALDEC_PORT": str(port),
               "CALDEC_LOG_LEVEL": "warning"}  # fmt: skip
        caldec = str(venv / "bin" / "caldec")
        subprocess.run([caldec, "migrate"], env=env, check=True, capture_output=True, cwd=work)
        started = time.perf_counter()
        server = subprocess.Popen([caldec, "serve"], env=env, cwd=work,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        try:
            probe = [str(py), "-c", f"import httpx; httpx.get('{base}/healthz').raise_for_status()"]
            while subprocess.run(probe, capture_output=True).returncode != 0:
                if server.poll() is not None or time.perf_counter() - started > 120:
                    raise RuntimeError("caldec serve did not start")
                time.sleep(0.05)
            result["first_healthz_s_upper_bound"] = round(time.perf_counter() - started, 2)
            session = subprocess.run([str(py), "-c", SESSION, base], capture_output=True,
                                     text=True, cwd=work)  # fmt: skip
            if session.returncode != 0:
                raise RuntimeError(f"the bandit session failed: {session.stderr[-2000:]}")
            result["session"] = json.loads(session.stdout)
            order = subprocess.run([str(py), "-c", (
                "import httpx, json; r = httpx.post("
                f"'{base}/order', json={{'event_id': 'o1', 'item': 'x', 'store': 's', "
                "'date': '2017-01-02', 'inventory': [0, 0, 0]}); "
                "print(json.dumps([r.status_code, r.json()]))")],
                capture_output=True, text=True)  # fmt: skip
            result["order_without_extra"] = json.loads(order.stdout)
        finally:
            server.terminate()
            server.wait(timeout=30)
        ok = (
            float(str(result["venv_mb"])) <= 400 and not leaked
            and result["session"]["decisions"] == 200  # type: ignore[index]
            and result["order_without_extra"][0] == 501  # type: ignore[index]
        )  # fmt: skip
        result["ok"] = ok
        print(json.dumps(result, indent=1))
        return 0 if ok else 1
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
