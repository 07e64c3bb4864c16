"""Quotas per policy (issue 26, item 7), on real databases: evaluations (per-policy quota,
fair runner, time limit, cancel); the helpers here serve ``test_version_blobs.py`` too."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select, update
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.app import create_app
from caldec.service.bandits import blobs, evaluation_jobs, evaluation_runner
from caldec.service.bandits.evaluation_runner import EvaluationRunner
from caldec.service.bandits.tables import EvaluationRow, ModelVersionRow, PolicyRow
from caldec.service.core.db import utcnow
from tests.service.bandits.test_api import D, assert_error, choose, create
from tests.service.bandits.test_logs import CANDIDATES, _play
from tests.service.conftest import fetch_all, make_settings

PROBE = [0.3, -0.2, 0.5, 1.0]
JOBS = "/policies/{name}/evaluations"


# --- helpers ---------------------------------------------------------------------------------


@pytest.fixture
def app_client(migrated_url: str) -> Iterator[TestClient]:
    """A client whose own evaluation runner is stopped: jobs stay queued until a test runs
    them with a runner of its own."""
    with TestClient(create_app(make_settings(migrated_url))) as client:
        client.app.state.evaluations.stop()  # type: ignore[attr-defined]
        yield client


def _factory(client: TestClient) -> sessionmaker[Session]:
    return client.app.state.session_factory  # type: ignore[attr-defined,no-any-return]


def _post(client: TestClient, name: str = "p") -> dict[str, Any]:
    import json

    response = client.post(JOBS.format(name=name), json={"candidates": json.loads(CANDIDATES)})
    assert response.status_code == 202, response.text
    return response.json()  # type: ignore[no-any-return]


def _status(client: TestClient, job_id: int, name: str = "p") -> dict[str, Any]:
    return client.get(f"{JOBS.format(name=name)}/{job_id}").json()  # type: ignore[no-any-return]


def _wait_for(
    client: TestClient, job_id: int, statuses: tuple[str, ...], seconds: float = 30.0
) -> dict[str, Any]:
    deadline = time.monotonic() + seconds
    got: dict[str, Any] = {}
    while time.monotonic() < deadline:
        got = _status(client, job_id)
        if got["status"] in statuses:
            return got
        time.sleep(0.02)
    raise AssertionError(f"evaluation {job_id} never became {statuses}: {got}")


def _evaluations(url: str) -> list[tuple[int, str]]:
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(
            select(EvaluationRow.id, EvaluationRow.status).order_by(EvaluationRow.id)
        ).all()
    engine.dispose()
    return [(int(i), str(s)) for i, s in rows]


def _blob_bytes(url: str) -> int:
    engine = create_engine(url)
    with Session(engine) as session:
        used = blobs.blob_bytes(session)
    engine.dispose()
    return used


def _versions(url: str, policy: str = "p") -> list[tuple[int, str, int, bool, int | None]]:
    """``(version, reason, bytes of state, has recalibrator, blob_version)`` in order."""
    rows = fetch_all(
        url,
        select(
            ModelVersionRow.version,
            ModelVersionRow.reason,
            func.length(ModelVersionRow.state),
            ModelVersionRow.recalibrator.is_not(None),
            ModelVersionRow.blob_version,
        )
        .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
        .where(PolicyRow.name == policy)
        .order_by(ModelVersionRow.version),
    )
    return [(int(v), str(r), int(n or 0), bool(c), b) for v, r, n, c, b in rows]


def _feed(client: TestClient, policy: str, n: int, seed: int, noise: float = 0.5) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(8, D))
    for i in range(n):
        x = rng.normal(size=D)
        out = choose(client, policy, [float(v) for v in x], event_id=f"{policy}-{seed}-{i}")
        reward = float(x @ theta["abcdefgh".index(out["arm"])] + noise * rng.normal())
        answer = client.post(
            "/webhooks/reward", json={"event_id": out["event_id"], "reward": reward}
        )
        assert answer.status_code == 200, answer.text


def _probe(client: TestClient, policy: str = "p") -> list[dict[str, float]]:
    return [
        {k: v for k, v in s.items() if k != "probability"}
        for s in choose(client, policy, PROBE)["scores"]
    ]


def _refit_accepted(
    client: TestClient, policy: str
) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """A new CalLinUCB policy that assumes unit noise, fed 0.1: its refit's recalibrator is
    accepted (version 2). Its scores on ``PROBE`` before and after the refit."""
    create(client, policy, refit_every_n=10**6, estimate_noise=False)
    prior = _probe(client, policy)
    _feed(client, policy, 120, seed=0, noise=0.1)
    assert _ok(client.post(f"/policies/{policy}/refit"))["model_version"] == 2
    return prior, _probe(client, policy)


def _without(probe: list[dict[str, float]], arm: str) -> list[dict[str, float]]:
    return [s for s in probe if s["arm"] != arm]


def _ok(response: Any, status: int = 200) -> dict[str, Any]:
    assert response.status_code == status, response.text
    return response.json()  # type: ignore[no-any-return]


# --- evaluations -----------------------------------------------------------------------------


def test_the_evaluation_quota_is_per_policy(app_client: TestClient, migrated_url: str) -> None:
    create(app_client, "p")
    create(app_client, "q")
    jobs = [_post(app_client, "p") for _ in range(evaluation_jobs.MAX_UNFINISHED)]
    assert {j["status"] for j in jobs} == {"queued"}
    stored = _evaluations(migrated_url)
    refused = app_client.post(
        JOBS.format(name="p"), json={"candidates": [{"name": "u", "algorithm": "uniform"}]}
    )
    assert_error(refused, 409, "quota_exceeded")
    assert "'p'" in refused.json()["detail"]
    assert _evaluations(migrated_url) == stored  # nothing written
    # another policy is not held up by p's queue
    assert _post(app_client, "q")["status"] == "queued"
    # a cancelled job leaves the quota
    _ok(app_client.delete(f"{JOBS.format(name='p')}/{jobs[0]['id']}"))
    assert _post(app_client, "p")["status"] == "queued"


def test_cancel_a_queued_job_and_the_refusals(app_client: TestClient, migrated_url: str) -> None:
    create(app_client, "p")
    create(app_client, "q")
    job = _post(app_client, "p")
    cancelled = _ok(app_client.delete(f"{JOBS.format(name='p')}/{job['id']}"))
    assert cancelled["status"] == "cancelled" and cancelled["finished_at"] is not None
    assert cancelled["id"] == job["id"] and cancelled["result"] is None
    assert _evaluations(migrated_url) == [(job["id"], "cancelled")]
    assert _status(app_client, job["id"])["status"] == "cancelled"
    again = app_client.delete(f"{JOBS.format(name='p')}/{job['id']}")
    assert_error(again, 409, "conflict")
    assert "cancelled" in again.json()["detail"]
    # another policy's job, an unknown job, an unknown policy: 404, and nothing changes
    assert_error(app_client.delete(f"{JOBS.format(name='q')}/{job['id']}"), 404, "not_found")
    assert_error(app_client.delete(f"{JOBS.format(name='p')}/999999"), 404, "not_found")
    assert_error(app_client.delete(f"{JOBS.format(name='nope')}/{job['id']}"), 404, "not_found")
    other = _post(app_client, "q")
    assert_error(app_client.delete(f"{JOBS.format(name='p')}/{other['id']}"), 404, "not_found")
    assert _evaluations(migrated_url) == [(job["id"], "cancelled"), (other["id"], "queued")]
    # a cancelled job is never run; a finished one cannot be cancelled
    runner = EvaluationRunner(_factory(app_client))
    assert runner.run_next() and not runner.run_next()
    assert _status(app_client, job["id"])["status"] == "cancelled"
    failed = _status(app_client, other["id"], "q")  # q has no rewarded rounds
    assert failed["status"] == "failed"
    refused = app_client.delete(f"{JOBS.format(name='q')}/{other['id']}")
    assert_error(refused, 409, "conflict")
    assert _evaluations(migrated_url)[-1] == (other["id"], "failed")


def test_a_running_job_stops_when_cancelled_and_a_late_result_is_discarded(
    migrated_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    started, returned = threading.Event(), threading.Event()
    checks_seen: list[int] = []

    def slow(log: Any, request: Any, check: Any = None, **_: Any) -> dict[str, Any]:
        started.set()
        try:
            for i in range(3000):  # 30 s at most
                check()
                checks_seen.append(i)
                time.sleep(0.01)
            return {"finished": True}
        finally:
            returned.set()

    monkeypatch.setattr(evaluation_runner, "evaluate_log", slow)
    with TestClient(create_app(make_settings(migrated_url))) as client:
        client.app.state.evaluations.beat_seconds = 0.05  # type: ignore[attr-defined]
        create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
        _play(client, 20)
        job = _post(client)
        assert started.wait(20)
        assert _status(client, job["id"])["status"] == "running"
        cancelled = _ok(client.delete(f"{JOBS.format(name='p')}/{job['id']}"))
        assert cancelled["status"] == "cancelled"
        assert returned.wait(5)  # the beat saw the cancel, the next check stopped it
        assert len(checks_seen) < 3000
        time.sleep(0.1)
        final = _status(client, job["id"])
        assert final["status"] == "cancelled" and final["result"] is None
        assert final["error"] is None

    # a computation with no check left finishes after the cancel: its result is discarded
    def stuck(log: Any, request: Any, check: Any = None, **_: Any) -> dict[str, Any]:
        started.set()
        time.sleep(1.0)
        returned.set()
        return {"finished": True}

    started.clear()
    returned.clear()
    monkeypatch.setattr(evaluation_runner, "evaluate_log", stuck)
    with TestClient(create_app(make_settings(migrated_url))) as client:
        job = _post(client)
        assert started.wait(20)
        _ok(client.delete(f"{JOBS.format(name='p')}/{job['id']}"))
        assert returned.wait(5)
        time.sleep(0.2)
        final = _status(client, job["id"])
        assert final["status"] == "cancelled" and final["result"] is None


def test_an_evaluation_past_its_time_limit_fails_saying_it_timed_out(
    migrated_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        runner = client.app.state.evaluations  # type: ignore[attr-defined]
        create(client, algorithm="linucb", exploration="epsilon", epsilon=0.3)
        _play(client, 50)
        runner.timeout_seconds = 1e-6  # the real evaluation: stopped at its first check
        job = _post(client)
        failed = _wait_for(client, job["id"], ("done", "failed"))
        assert failed["status"] == "failed" and "timed out" in failed["error"], failed
        assert failed["result"] is None and failed["finished_at"] is not None

        # stuck in a phase with no check: the beat fails it at the limit, the result is dropped
        returned = threading.Event()

        def stuck(log: Any, request: Any, check: Any = None, **_: Any) -> dict[str, Any]:
            time.sleep(3.0)
            returned.set()
            return {"finished": True}

        monkeypatch.setattr(evaluation_runner, "evaluate_log", stuck)
        runner.timeout_seconds = 0.5
        runner.beat_seconds = 0.05
        started = time.monotonic()
        job = _post(client)
        failed = _wait_for(client, job["id"], ("done", "failed"))
        assert time.monotonic() - started < 2.5 and not returned.is_set()
        assert failed["status"] == "failed" and "timed out after 0.5 s" in failed["error"]
        assert returned.wait(10)
        time.sleep(0.2)
        assert _status(client, job["id"])["result"] is None
        # the next job runs (a policy's timed-out job holds nothing up)
        monkeypatch.undo()
        runner.timeout_seconds = 60.0
        done = _wait_for(client, _post(client)["id"], ("done", "failed"))
        assert done["status"] == "done", done


def test_the_runner_takes_turns_across_policies(app_client: TestClient, migrated_url: str) -> None:
    create(app_client, "p")
    create(app_client, "q")
    p_jobs = [_post(app_client, "p")["id"] for _ in range(4)]
    q_jobs = [_post(app_client, "q")["id"] for _ in range(2)]
    runner = EvaluationRunner(_factory(app_client))
    order = []
    while (job_id := runner.next_job()) is not None:
        order.append(job_id)
        assert runner.run(job_id)
    assert order == [p_jobs[0], q_jobs[0], p_jobs[1], q_jobs[1], p_jobs[2], p_jobs[3]]
    assert {s for _, s in _evaluations(migrated_url)} == {"failed"}  # no rewarded rounds

    # a policy with a job running (in any process) waits for the others' queued ones
    older, newer = _post(app_client, "p")["id"], _post(app_client, "q")["id"]
    running = _post(app_client, "p")["id"]
    engine = create_engine(migrated_url)
    with engine.begin() as conn:
        conn.execute(
            update(EvaluationRow)
            .where(EvaluationRow.id == running)
            .values(status="running", claim="elsewhere", heartbeat_at=utcnow())
        )
    engine.dispose()
    fresh = EvaluationRunner(_factory(app_client))  # serves no policy yet
    assert fresh.next_job() == newer
    assert fresh.run(newer)
    assert fresh.next_job() == older


# --- versions and blobs ----------------------------------------------------------------------
