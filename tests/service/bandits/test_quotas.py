"""Quotas per policy and bounded growth (issue 26, item 7), on real databases: evaluations
(per-policy quota, fair runner, time limit, cancel) and model versions that store blobs only
when the model changes (pointers, pruning, the database's blob budget)."""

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
from caldec.service.bandits import evaluation_jobs, versions
from caldec.service.bandits.evaluation_jobs import EvaluationRunner
from caldec.service.bandits.tables import EvaluationRow, ModelVersionRow, PolicyRow
from caldec.service.db import utcnow
from tests.service.bandits.test_api import ARMS, D, assert_error, choose, create, row_counts
from tests.service.bandits.test_logs import CANDIDATES, _play
from tests.service.conftest import make_settings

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
        used = versions.blob_bytes(session)
    engine.dispose()
    return used


def _versions(url: str, policy: str = "p") -> list[tuple[int, str, int, bool, int | None]]:
    """``(version, reason, bytes of state, has recalibrator, blob_version)`` in order."""
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(
            select(
                ModelVersionRow.version,
                ModelVersionRow.reason,
                func.length(ModelVersionRow.state),
                ModelVersionRow.recalibrator.is_not(None),
                ModelVersionRow.blob_version,
            )
            .join(PolicyRow, PolicyRow.id == ModelVersionRow.policy_id)
            .where(PolicyRow.name == policy)
            .order_by(ModelVersionRow.version)
        ).all()
    engine.dispose()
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

    monkeypatch.setattr(evaluation_jobs, "evaluate_log", slow)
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
    monkeypatch.setattr(evaluation_jobs, "evaluate_log", stuck)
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

        monkeypatch.setattr(evaluation_jobs, "evaluate_log", stuck)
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


def test_archive_unarchive_retire_and_rollback_store_no_blob(migrated_url: str) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        create(client, "p", algorithm="linucb")
        _feed(client, "p", 30, seed=0)
        _ok(client.post("/policies/p/arms", json={"arm": "d"}), 201)  # v2: a new model
        _feed(client, "p", 20, seed=1)
        probe = _probe(client)
        used, stored = _blob_bytes(migrated_url), _versions(migrated_url)
        assert [v[1] for v in stored] == ["initial", "arms"]
        for _ in range(5):
            assert _ok(client.post("/policies/p/archive"))["status"] == "archived"
            assert _ok(client.post("/policies/p/unarchive"))["status"] == "serving"
        _ok(client.delete("/policies/p/arms/a"))  # retired: the model is unchanged
        _ok(client.post("/policies/p/arms", json={"arm": "a"}), 201)  # and back
        assert _probe(client) == probe
        assert _ok(client.post("/policies/p/rollback", json={"version": 2}))["model_version"] == 15
        assert _ok(client.post("/policies/p/rollback", json={"version": 7}))["model_version"] == 16
        assert _blob_bytes(migrated_url) == used
        after = _versions(migrated_url)
        assert after[:2] == stored
        for version, reason, size, recal, points in after[2:]:
            assert size == 0 and not recal and points == 2, (version, reason)
        served = _probe(client)
    with TestClient(create_app(make_settings(migrated_url))) as client:
        assert _probe(client) == served


def test_a_reset_with_the_first_arms_shares_the_initial_blobs(migrated_url: str) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        create(client, "cal", refit_every_n=10**6)
        prior = _probe(client, "cal")
        _feed(client, "cal", 40, seed=0)
        used = _blob_bytes(migrated_url)
        assert _ok(client.post("/policies/cal/reset"))["model_version"] == 2
        assert _probe(client, "cal") == prior
        assert _blob_bytes(migrated_url) == used
        assert _versions(migrated_url, "cal")[-1] == (2, "reset", 0, False, 1)
    with TestClient(create_app(make_settings(migrated_url))) as client:
        assert _probe(client, "cal") == prior


def test_a_restart_serves_the_same_model_after_archive_rollback_and_reset_chains(
    migrated_url: str,
) -> None:
    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as client:
        # unit noise assumed, 0.1 observed: the refit's recalibrator is accepted (version 2)
        create(client, "p", refit_every_n=10**6, estimate_noise=False)
        prior = _probe(client)
        _feed(client, "p", 120, seed=0, noise=0.1)
        assert _ok(client.post("/policies/p/refit"))["model_version"] == 2
        refit = _probe(client)
        _feed(client, "p", 30, seed=1)
        _ok(client.post("/policies/p/archive"))  # v3 -> v2's blobs, at v2's position
        _ok(client.post("/policies/p/unarchive"))  # v4
        learned = _probe(client)
        assert learned != refit
    with TestClient(create_app(settings)) as client:  # v2 + the 30 rewards replayed
        assert _probe(client) == learned
        assert _ok(client.post("/policies/p/rollback", json={"version": 3}))["model_version"] == 5
        assert _probe(client) == refit
        _feed(client, "p", 10, seed=2)
        _ok(client.delete("/policies/p/arms/b"))  # v6 -> v2's blobs, at v5's position
        retired = _probe(client)
    with TestClient(create_app(settings)) as client:
        assert _probe(client) == retired
        assert _ok(client.post("/policies/p/reset"))["model_version"] == 7  # -> v1's blobs
        assert _probe(client) == _without(prior, "b")  # b stays retired
    with TestClient(create_app(settings)) as client:
        assert _probe(client) == _without(prior, "b")
        assert _ok(client.post("/policies/p/rollback", json={"version": 6}))["model_version"] == 8
        assert _probe(client) == _without(refit, "b")  # v6 is v2's model at v5's position
    with TestClient(create_app(settings)) as client:
        assert _probe(client) == _without(refit, "b")
    pointers = {v: points for v, _, _, _, points in _versions(migrated_url)}
    assert pointers == {1: None, 2: None, 3: 2, 4: 2, 5: 2, 6: 2, 7: 1, 8: 2}


def test_pruning_keeps_the_blobs_a_kept_version_points_at(migrated_url: str) -> None:
    settings = make_settings(migrated_url, keep_versions=2)
    with TestClient(create_app(settings)) as client:
        create(client, "p", algorithm="linucb")
        _feed(client, "p", 20, seed=0)
        _ok(client.post("/policies/p/arms", json={"arm": "d"}), 201)  # v2
        for _ in range(3):  # v3..v8, all pointing at v2
            _ok(client.post("/policies/p/archive"))
            _ok(client.post("/policies/p/unarchive"))
        sizes = {v: size for v, _, size, _, _ in _versions(migrated_url)}
        assert sizes[1] > 0 and sizes[2] > 0
        probe = _probe(client)
    with TestClient(create_app(settings)) as client:
        assert _probe(client) == probe
        assert _ok(client.post("/policies/p/rollback", json={"version": 5}))["model_version"] == 9
        assert _probe(client) == probe  # no reward since v2's position
        _ok(client.post("/policies/p/arms", json={"arm": "e"}), 201)  # v10: a new model
        _ok(client.post("/policies/p/archive"))  # v11 -> v10: nothing kept points at v2 now
        sizes = {v: size for v, _, size, _, _ in _versions(migrated_url)}
        assert sizes[2] == 0 and sizes[10] > 0 and sizes[1] > 0
        assert_error(client.post("/policies/p/rollback", json={"version": 5}), 409, "conflict")
        assert_error(client.post("/policies/p/rollback", json={"version": 2}), 409, "conflict")
        _ok(client.post("/policies/p/unarchive"))
        served = _probe(client)
    with TestClient(create_app(settings)) as client:
        assert _probe(client) == served
        assert _ok(client.post("/policies/p/rollback", json={"version": 1}))["model_version"] == 13


def test_publish_pruning_keeps_a_published_version_a_kept_one_points_at(
    migrated_url: str,
) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        create(client, "p", algorithm="linucb")
    engine = create_engine(migrated_url)
    with Session(engine) as session:
        policy_id = session.scalars(select(PolicyRow.id).where(PolicyRow.name == "p")).one()
        for number, reason, points in (
            (2, "publish", None),
            (3, "publish", None),
            (4, "archive", 2),
        ):
            session.add(
                ModelVersionRow(
                    policy_id=policy_id, version=number, reason=reason,
                    state=b"" if points else b"x" * 100, recalibrator=None, log_position=0,
                    n_calibration=0, refit_mark=0, metrics={}, blob_version=points,
                )
            )  # fmt: skip
        session.commit()
        versions.prune_blobs(session, policy_id, 4, 1, reason="publish")
    engine.dispose()
    sizes = {v: size for v, _, size, _, _ in _versions(migrated_url)}
    assert sizes == {1: sizes[1], 2: 100, 3: 0, 4: 0} and sizes[1] > 0


def test_the_blob_budget_refuses_a_write_and_writes_nothing(migrated_url: str) -> None:
    d = 100  # 3 arms: a state of about 480 KB; with a fourth arm 640 KB, over 1 MiB together
    settings = make_settings(migrated_url, max_blob_bytes=1024**2)
    context = [0.01 * i for i in range(d)]
    with TestClient(create_app(settings)) as client:
        body = {"name": "p", "algorithm": "linucb", "arms": ARMS, "n_features": d}
        _ok(client.post("/policies", json=body), 201)
        scores = choose(client, "p", context)["scores"]
        rows, used = row_counts(migrated_url), _blob_bytes(migrated_url)
        refused = client.post("/policies/p/arms", json={"arm": "d"})
        assert_error(refused, 409, "quota_exceeded")
        assert "CALDEC_MAX_BLOB_BYTES" in refused.json()["detail"]
        assert row_counts(migrated_url) == rows and _blob_bytes(migrated_url) == used
        policy = client.get("/policies/p").json()
        assert policy["arms"] == ARMS and policy["model_version"] == 1
        assert choose(client, "p", context)["scores"] == scores
        # what stores no blob still works under the budget
        assert _ok(client.post("/policies/p/archive"))["model_version"] == 2
        assert _ok(client.post("/policies/p/unarchive"))["model_version"] == 3
        assert _ok(client.post("/policies/p/reset"))["model_version"] == 4
        assert _blob_bytes(migrated_url) == used
    with TestClient(create_app(settings)) as client:
        assert client.get("/policies/p").json()["arms"] == ARMS
        assert choose(client, "p", context)["scores"] == scores


def test_the_blob_budget_refuses_a_new_policy_and_writes_nothing(migrated_url: str) -> None:
    settings = make_settings(migrated_url, max_blob_bytes=1024**2)
    with TestClient(create_app(settings)) as client:
        small = {"name": "small", "algorithm": "linucb", "arms": ARMS, "n_features": 120}
        _ok(client.post("/policies", json=small), 201)  # about 690 KB of state
        rows = row_counts(migrated_url)
        refused = client.post("/policies", json={**small, "name": "second"})  # 1.4 MB in all
        assert_error(refused, 409, "quota_exceeded")
        assert "CALDEC_MAX_BLOB_BYTES" in refused.json()["detail"]
        assert row_counts(migrated_url) == rows
        assert client.get("/policies/second").status_code == 404


def test_another_process_loads_a_version_that_shares_blobs(migrated_url: str) -> None:
    from caldec.service.bandits.jobs import sync_from_database

    settings = make_settings(migrated_url)
    with TestClient(create_app(settings)) as first, TestClient(create_app(settings)) as second:
        create(first, "p", algorithm="linucb")
        _feed(first, "p", 30, seed=0)
        state = second.app.state  # type: ignore[attr-defined]
        sync_from_database(state.session_factory, state.registry)
        assert _probe(second) == _probe(first)
        _ok(first.post("/policies/p/archive"))  # v2 -> v1's blobs, at v1's position
        sync_from_database(state.session_factory, state.registry)
        assert_error(second.post("/choose-arm", json={"policy": "p", "context": PROBE}), 409)
        _ok(first.post("/policies/p/unarchive"))
        _ok(first.post("/policies/p/rollback", json={"version": 2}))  # the prior, no reward
        sync_from_database(state.session_factory, state.registry)
        assert _probe(second) == _probe(first)
        # and an arm change on the second builds on the newest version
        _ok(second.delete("/policies/p/arms/c"))
        assert [v[4] for v in _versions(migrated_url)] == [None, 1, 1, 1, 1]
