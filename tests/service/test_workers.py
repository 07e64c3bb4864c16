"""``caldec serve --workers 3``: real uvicorn worker processes on one database.

One learner applies every logged reward exactly once (its published version equals an
independent replay of the log), every worker serves the newest published version within the
documented bound, and when the learner is killed another worker takes over.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, func, select

from caldec.models.persistence import decode_state
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow, RewardRow
from tests.service.test_durability import ARMS, PROBES, D, _free_port, _replay, _stream

pytestmark = pytest.mark.slow

WORKERS = 3
INTERVAL = 0.25  # CALDEC_SCHEDULER_INTERVAL_SECONDS
BOUND = 2 * INTERVAL + 2.0  # two passes plus loading a version, with room for a loaded machine


@contextmanager
def cluster(url: str, port: int, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    env = {
        **os.environ,
        "CALDEC_DATABASE_URL": url,
        "CALDEC_PORT": str(port),
        "CALDEC_SCHEDULER_INTERVAL_SECONDS": str(INTERVAL),
        "CALDEC_LOG_LEVEL": "warning",
    }
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "caldec.cli.serve", "serve", "--workers", str(WORKERS)],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 90
        while len(roles(port, 30)) < WORKERS:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"workers did not start: {log.read_text()[-3000:]}")
            time.sleep(0.2)
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def fresh(port: int, method: str, path: str, **kwargs: Any) -> httpx.Response:
    """One request on a new connection, so the kernel hands it to any worker."""
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as client:
        return client.request(method, path, **kwargs)


def roles(port: int, tries: int) -> dict[int, str]:
    seen: dict[int, str] = {}
    for _ in range(tries):
        try:
            body = fresh(port, "GET", "/healthz").json()
        except httpx.HTTPError:
            continue
        if "pid" in body:
            seen[int(body["pid"])] = str(body["role"])
    return seen


def newest(url: str, name: str) -> tuple[int, int, int]:
    """(newest version, its log position, the policy's newest reward id)."""
    engine = create_engine(url)
    with engine.connect() as conn:
        policy = conn.execute(select(PolicyRow.id).where(PolicyRow.name == name)).scalar_one()
        version = conn.execute(
            select(ModelVersionRow.version, ModelVersionRow.log_position)
            .where(ModelVersionRow.policy_id == policy)
            .order_by(ModelVersionRow.version.desc())
            .limit(1)
        ).one()
        last = conn.scalar(select(func.max(RewardRow.id)).where(RewardRow.policy_id == policy))
    engine.dispose()
    return int(version[0]), int(version[1]), int(last or 0)


def wait_published(url: str, name: str, timeout: float = 20.0) -> int:
    deadline = time.monotonic() + timeout
    while True:
        version, position, last = newest(url, name)
        if position == last:
            return version
        assert time.monotonic() < deadline, f"{name}: published position {position} < {last}"
        time.sleep(0.1)


def wait_settled(url: str, name: str) -> int:
    """The newest version once it has stayed the newest for ``BOUND`` seconds: publishing the
    learned rewards can be followed by a recalibrator refit at the same log position (a newer
    version of the same data), which the workers then serve instead. More than two newer
    versions at one log position (a refit loop) fail, so this always ends."""
    version = wait_published(url, name)
    first = version
    while True:
        time.sleep(BOUND)
        again = wait_published(url, name)
        if again == version:
            return version
        assert again - first <= 2, f"{name}: versions {first}..{again} at one log position"
        version = again


def assert_served_equals_replay(url: str, port: int, name: str, version: int) -> None:
    """Fresh-connection probes reach every worker (30 tries: a worker is missed with
    probability (2/3)^30); each must serve ``version`` and the replay's scores."""
    replayed = _replay(url, name)
    for i in range(30):
        probe = PROBES[i % len(PROBES)]
        served = fresh(
            port, "POST", "/choose-arm", json={"policy": name, "context": probe.tolist()}
        )
        assert served.status_code == 200, served.text
        body = served.json()
        assert body["model_version"] == version
        expected = replayed.score(probe)
        np.testing.assert_allclose([s["mean"] for s in body["scores"]], expected.mean, rtol=1e-9)
        np.testing.assert_allclose([s["ucb"] for s in body["scores"]], expected.ucb, rtol=1e-9)


def assert_published_equals_replay(url: str, name: str) -> None:
    engine = create_engine(url)
    with engine.connect() as conn:
        policy = conn.execute(select(PolicyRow.id).where(PolicyRow.name == name)).scalar_one()
        state = conn.execute(
            select(ModelVersionRow.state)
            .where(ModelVersionRow.policy_id == policy)
            .order_by(ModelVersionRow.version.desc())
            .limit(1)
        ).scalar_one()
    engine.dispose()
    stored = decode_state(state)
    replayed = _replay(url, name).regression_state()
    for key in ("A", "b", "n"):
        np.testing.assert_allclose(stored[key], replayed[key], rtol=1e-12, atol=1e-12)


def stream(port: int, seconds: float, seed: int) -> dict[str, float]:
    decisions: dict[str, str] = {}
    rewards: dict[str, float] = {}
    stop = threading.Event()
    threads = [
        threading.Thread(
            target=_stream,
            args=(f"http://127.0.0.1:{port}", name, seed + k, stop, decisions, rewards),
        )
        for k, name in enumerate(["cal", "lin", "cal", "lin"])
    ]
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    return rewards


def test_many_workers_one_learner_exactly_once_and_bounded_propagation(
    migrated_url: str, tmp_path: Path
) -> None:
    port = _free_port()
    log = tmp_path / "server.log"
    with cluster(migrated_url, port, log):
        seen = roles(port, 40)
        assert len(seen) == WORKERS and sorted(seen.values()).count("learner") == 1, seen
        for name, algorithm in (("cal", "callinucb"), ("lin", "linucb")):
            body = {
                "name": name, "algorithm": algorithm, "arms": ARMS, "n_features": D,
                "refit_every_n": 15, "calibration_fraction": 0.3 if name == "cal" else 0.0,
            }  # fmt: skip
            assert fresh(port, "POST", "/policies", json=body).status_code == 201
        rewards = stream(port, 6.0, seed=1)
        assert len(rewards) >= 100, log.read_text()[-3000:]
        for name in ("cal", "lin"):
            version = wait_settled(migrated_url, name)
            assert_published_equals_replay(migrated_url, name)
            assert_served_equals_replay(migrated_url, port, name, version)

        # one more reward: how long until every worker serves the version that learned it?
        event = fresh(port, "POST", "/choose-arm", json={"policy": "lin", "context": [1.0] * D})
        sent = time.monotonic()
        ack = fresh(
            port,
            "POST",
            "/webhooks/reward",
            json={"event_id": event.json()["event_id"], "reward": 3},
        )
        assert ack.status_code == 200
        target = wait_published(migrated_url, "lin")
        while True:
            versions = {
                fresh(port, "GET", "/policies/lin").json()["model_version"] for _ in range(15)
            }
            if versions == {target}:
                break
            assert time.monotonic() - sent < BOUND, (versions, target)
        print(f"propagation: {time.monotonic() - sent:.2f} s (bound {BOUND} s)")

        # kill -9 the learner: another worker takes the lock and goes on learning
        learner = next(pid for pid, role in roles(port, 40).items() if role == "learner")
        os.kill(learner, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while True:
            now = roles(port, 30)
            if learner not in now and sorted(now.values()).count("learner") == 1:
                break
            assert time.monotonic() < deadline, f"no new learner: {now}"
            time.sleep(0.2)
        more = stream(port, 3.0, seed=50)
        assert len(more) >= 20
        for name in ("cal", "lin"):
            version = wait_settled(migrated_url, name)
            assert_published_equals_replay(migrated_url, name)
            assert_served_equals_replay(migrated_url, port, name, version)
        metrics = fresh(port, "GET", "/metrics").text
        assert "caldec_decisions_total" in metrics
