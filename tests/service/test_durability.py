"""Kill -9 a real uvicorn process mid-stream; nothing acknowledged may be lost, and the restarted
server's state must equal an independent replay of the logged rewards."""

from __future__ import annotations

import os
import signal
import socket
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
from sqlalchemy import create_engine, select

from caldec.models.bandits.callinucb import CalLinUCB, CalLinUCBConfig
from caldec.models.bandits.linucb import LinUCB, LinUCBConfig
from caldec.models.persistence import decode_state
from caldec.service.bandits.tables import DecisionRow, ModelVersionRow, PolicyRow, RewardRow

pytestmark = pytest.mark.slow

D, ARMS = 6, ["a", "b", "c", "d"]
PROBES = np.random.default_rng(99).normal(size=(5, D))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(env: dict[str, str], port: int, log: Path, wait: float = 60) -> Any:
    """``caldec serve`` with ``env`` (on top of the environment), once ``/healthz`` answers."""
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "caldec.cli.serve", "serve"],
            env={**os.environ, **env},
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + wait
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"server did not start: {log.read_text()[-2000:]}")
        time.sleep(0.1)


@contextmanager
def server(
    url: str, port: int, log: Path, scheduler: float = 0.1
) -> Iterator[subprocess.Popen[bytes]]:
    env = {
        "CALDEC_DATABASE_URL": url,
        "CALDEC_PORT": str(port),
        "CALDEC_SCHEDULER_INTERVAL_SECONDS": str(scheduler),
        "CALDEC_LOG_LEVEL": "warning",
    }
    proc = start_server(env, port, log)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def _stream(
    base: str,
    policy: str,
    seed: int,
    stop: threading.Event,
    decisions: dict[str, str],
    rewards: dict[str, float],
) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(len(ARMS), D))
    with httpx.Client(base_url=base, timeout=5) as client:
        i = 0
        while not stop.is_set():
            x = rng.normal(size=D)
            event = f"{policy}-{seed}-{i}"
            i += 1
            try:
                r = client.post(
                    "/choose-arm", json={"policy": policy, "context": x.tolist(), "event_id": event}
                )
                if r.status_code != 200:
                    continue
                decisions[event] = r.json()["arm"]
                reward = float(x @ theta[ARMS.index(r.json()["arm"])] + 0.3 * rng.normal())
                r = client.post("/webhooks/reward", json={"event_id": event, "reward": reward})
                if r.status_code == 200:
                    rewards[event] = reward
            except httpx.HTTPError:
                return  # the server is gone


def _replay(url: str, name: str) -> LinUCB:
    """Rebuild a policy from its first version and every logged reward, without service code."""
    engine = create_engine(url)
    with engine.connect() as conn:
        policy = conn.execute(select(PolicyRow).where(PolicyRow.name == name)).one()
        first, latest = (
            conn.execute(
                select(ModelVersionRow)
                .where(ModelVersionRow.policy_id == policy.id)
                .order_by(ModelVersionRow.version.asc() if asc else ModelVersionRow.version.desc())
                .limit(1)
            ).one()
            for asc in (True, False)
        )
        rows = conn.execute(
            select(
                RewardRow.reward,
                DecisionRow.arm_index,
                DecisionRow.context,
                DecisionRow.is_calibration,
            )
            .join(DecisionRow, DecisionRow.id == RewardRow.decision_id)
            .where(RewardRow.policy_id == policy.id)
            .order_by(RewardRow.id)
        ).all()
    engine.dispose()
    p = policy.params
    common = {
        "n_arms": len(policy.arms),
        "n_features": policy.n_features,
        "alpha": p["alpha"],
        "ridge": p["ridge"],
        "estimate_noise": p["estimate_noise"],
        "refactor_every": p["refactor_every"],
    }
    model: LinUCB
    if policy.algorithm == "callinucb":
        model = CalLinUCB(
            CalLinUCBConfig(
                **common,
                min_calibration_points=p["min_calibration_points"],
                quantile_clip=p["quantile_clip"],
            )
        )
    else:
        model = LinUCB(LinUCBConfig(**common))
    model.load_state(decode_state(first.state))
    for row in rows:
        if not row.is_calibration:
            model.update(row.arm_index, np.asarray(row.context), row.reward)
    if isinstance(model, CalLinUCB) and latest.recalibrator is not None:
        model.load_recalibrator_state(decode_state(latest.recalibrator))
    return model


CYCLES = 5  # kill -9 under load this many times, restarting in between


def test_kill_9_loses_nothing_acknowledged_and_state_equals_a_log_replay(
    migrated_url: str, tmp_path: Path
) -> None:
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = tmp_path / "server.log"
    decisions: dict[str, str] = {}
    rewards: dict[str, float] = {}
    for cycle in range(CYCLES):
        with server(migrated_url, port, log) as proc:
            if cycle == 0:
                for name, algorithm in (("cal", "callinucb"), ("lin", "linucb")):
                    body = {
                        "name": name,
                        "algorithm": algorithm,
                        "arms": ARMS,
                        "n_features": D,
                        "refit_every_n": 15,
                        "calibration_fraction": 0.3 if name == "cal" else 0.0,
                    }
                    assert httpx.post(f"{base}/policies", json=body).status_code == 201
            stop = threading.Event()
            threads = [
                threading.Thread(
                    target=_stream,
                    args=(base, name, 10 * cycle + k, stop, decisions, rewards),
                )
                for k, name in enumerate(["cal", "cal", "lin", "cal"])
            ]
            for t in threads:
                t.start()
            target = len(rewards) + (400 if cycle == 0 else 150)
            deadline = time.monotonic() + 30
            while len(rewards) < target and time.monotonic() < deadline:
                time.sleep(0.05)
            proc.send_signal(signal.SIGKILL)  # mid-stream: requests are in flight
            proc.wait(timeout=10)
            stop.set()
            for t in threads:
                t.join(timeout=10)
    assert len(rewards) >= 100 * CYCLES, log.read_text()[-2000:]

    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        logged_decisions = dict(conn.execute(select(DecisionRow.event_id, DecisionRow.arm)).all())
        logged_rewards = dict(
            conn.execute(
                select(DecisionRow.event_id, RewardRow.reward).join(
                    RewardRow, RewardRow.decision_id == DecisionRow.id
                )
            ).all()
        )
        n_refits = len(
            conn.execute(select(ModelVersionRow.id).where(ModelVersionRow.reason == "refit")).all()
        )
    engine.dispose()
    assert all(logged_decisions.get(e) == arm for e, arm in decisions.items())
    assert all(logged_rewards.get(e) == r for e, r in rewards.items())
    assert n_refits >= 1  # versions were swapped in while the stream ran

    # no background refits now: the replay below must compare against a settled server
    with server(migrated_url, port, log, scheduler=0.0):
        for name in ("cal", "lin"):
            replayed = _replay(migrated_url, name)
            info = httpx.get(f"{base}/policies/{name}").json()
            assert info["counts"]["rewards"] == sum(1 for e in logged_rewards if e.startswith(name))
            for probe in PROBES:
                served = httpx.post(
                    f"{base}/choose-arm", json={"policy": name, "context": probe.tolist()}
                ).json()
                expected = replayed.score(probe)
                got = {
                    k: np.array([s[k] for s in served["scores"]]) for k in ("mean", "std", "ucb")
                }
                np.testing.assert_allclose(got["mean"], expected.mean, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(got["std"], expected.std, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(got["ucb"], expected.ucb, rtol=1e-12, atol=1e-12)
        # and it keeps serving and learning
        event = httpx.post(
            f"{base}/choose-arm", json={"policy": "lin", "context": [0.0] * D}
        ).json()
        done = httpx.post(
            f"{base}/webhooks/reward", json={"event_id": event["event_id"], "reward": 1}
        )
        assert done.status_code == 200
