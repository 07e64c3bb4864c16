"""The decision log's group commit against real SQLite files and PostgreSQL databases."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, func, select

from caldec.service.bandits.tables import DecisionRow, PolicyRow
from caldec.service.core.db import make_engine, utcnow
from caldec.service.core.errors import Conflict
from caldec.service.core.group_commit import GroupCommitter


def _row(event_id: str, policy_id: int) -> dict[str, Any]:
    return {
        "event_id": event_id,
        "policy_id": policy_id,
        "context": [0.5, -1.25, 3.0],
        "arm": "a",
        "arm_index": 0,
        "scores": [{"arm": "a", "mean": 0.1, "std": 0.2, "ucb": 0.3}],
        "model_version": 1,
        "is_calibration": True,
        "created_at": utcnow(),
        "settled": None,
    }


def _policy(url: str) -> int:
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(
            PolicyRow.__table__.insert(),
            [{"name": "p", "algorithm": "linucb", "arms": ["a"], "n_features": 3, "params": {},
              "created_at": utcnow()}],
        )  # fmt: skip
        policy_id = int(conn.scalar(select(PolicyRow.id)))
    engine.dispose()
    return policy_id


@pytest.mark.parametrize("mode", ["inline", "thread"])
def test_concurrent_writes_share_commits_and_only_the_clash_fails(
    migrated_url: str, mode: str
) -> None:
    policy_id = _policy(migrated_url)
    engine = make_engine(migrated_url)
    committer = GroupCommitter(
        engine,
        DecisionRow.__table__,
        mode=mode,
        on_conflict=lambda row: Conflict(f"taken: {row['event_id']}"),
    )
    committer.start()
    ids = [f"e{i}" for i in range(60)] + ["e7", "e42"]  # two clashes

    async def run() -> list[BaseException | None]:
        results = await asyncio.gather(
            *(committer.write(_row(e, policy_id)) for e in ids), return_exceptions=True
        )
        return list(results)

    try:
        results = asyncio.run(run())
    finally:
        committer.stop()
    failed = [ids[i] for i, r in enumerate(results) if isinstance(r, BaseException)]
    assert failed == ["e7", "e42"] or sorted(failed) == ["e42", "e7"]
    assert all(isinstance(r, Conflict) for r in results if r is not None)
    assert committer.rows == 60 and committer.batches < 60  # batches were shared
    with engine.connect() as conn:
        stored = conn.execute(select(DecisionRow.event_id, DecisionRow.context)).all()
        assert conn.scalar(select(func.count()).select_from(DecisionRow)) == 60
    assert {e for e, _ in stored} == set(ids)
    assert all(context == [0.5, -1.25, 3.0] for _, context in stored)  # read back by the ORM
    engine.dispose()


def test_a_refused_row_fails_alone_and_the_committer_goes_on(
    migrated_url: str,
) -> None:
    policy_id = _policy(migrated_url)
    engine = make_engine(migrated_url)
    committer = GroupCommitter(
        engine, DecisionRow.__table__, mode="inline", on_conflict=lambda row: Conflict("taken")
    )

    async def write(event_id: str, pid: int) -> BaseException | None:
        try:
            await committer.write(_row(event_id, pid))
        except BaseException as exc:  # noqa: BLE001 - the test inspects it
            return exc
        return None

    # a policy that does not exist: the foreign key refuses the row
    assert asyncio.run(write("bad", policy_id + 1000)) is not None
    assert asyncio.run(write("good", policy_id)) is None
    committer.stop()
    with engine.connect() as conn:
        assert "good" in set(conn.scalars(select(DecisionRow.event_id)))
    engine.dispose()


@pytest.mark.parametrize("mode", ["inline", "thread", "off"])
def test_every_decision_log_mode_serves_and_logs(migrated_url: str, mode: str) -> None:
    from fastapi.testclient import TestClient

    from caldec.service.app import create_app
    from tests.service.bandits.test_api import choose, create
    from tests.service.conftest import make_settings

    with TestClient(create_app(make_settings(migrated_url, decision_log=mode))) as client:
        create(client, algorithm="linucb")
        events = [choose(client, event_id=f"ev-{i}")["event_id"] for i in range(5)]
        assert (
            client.post(
                "/choose-arm", json={"policy": "p", "context": [0.0] * 4, "event_id": "ev-0"}
            ).status_code
            == 409
        )
        reward = client.post("/webhooks/reward", json={"event_id": events[0], "reward": 1.0})
        assert reward.status_code == 200
    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        assert sorted(conn.scalars(select(DecisionRow.event_id))) == sorted(events)
    engine.dispose()


@pytest.mark.postgres
@pytest.mark.parametrize("mode", ["inline", "thread"])
def test_a_row_the_database_refuses_fails_only_its_own_request_in_a_batch(
    postgres_url: str, mode: str
) -> None:
    """PostgreSQL refuses NUL in text (a DataError): with the batch it used to take down every
    request waiting on the same commit. Now only that request fails (422), the rest commit."""
    from caldec.service.core.errors import InvalidInput
    from caldec.service.migrate import upgrade

    upgrade(postgres_url)
    policy_id = _policy(postgres_url)
    engine = make_engine(postgres_url, timeout=2.0)
    committer = GroupCommitter(
        engine, DecisionRow.__table__, mode=mode, on_conflict=lambda row: Conflict("taken"),
        wait_seconds=0.02,
    )  # fmt: skip
    committer.start()
    ids = [f"bad\x00{i}" if i % 5 == 0 else f"ok-{i}" for i in range(40)]

    async def run() -> list[BaseException | None]:
        return list(
            await asyncio.gather(
                *(committer.write(_row(e, policy_id)) for e in ids), return_exceptions=True
            )
        )

    try:
        results = asyncio.run(run())
    finally:
        committer.stop()
    failed = {ids[i] for i, r in enumerate(results) if r is not None}
    assert failed == {e for e in ids if "\x00" in e}
    assert all(isinstance(r, InvalidInput) for r in results if r is not None)
    assert committer.batches < 32  # the good rows still shared commits
    with engine.connect() as conn:
        assert sorted(conn.scalars(select(DecisionRow.event_id))) == sorted(
            e for e in ids if "\x00" not in e
        )
    engine.dispose()


@pytest.mark.parametrize("lock", ["sqlite", "workers"])
def test_a_locked_sqlite_never_blocks_the_event_loop_and_fails_in_time(
    tmp_path: Any, lock: str
) -> None:
    """Inline group commit on SQLite: while another connection holds the write lock (or, with
    several workers, another process holds the ordering ``flock``) the batch is put back and
    retried (the loop keeps running), and after ``timeout`` it fails 503."""
    import fcntl
    import sqlite3
    import time

    from caldec.service.core.coordination import Coordination
    from caldec.service.core.errors import DatabaseUnavailable
    from caldec.service.migrate import upgrade

    url = f"sqlite:///{tmp_path / 'locked.db'}"
    upgrade(url)
    policy_id = _policy(url)
    engine = make_engine(url, timeout=0.5)
    coordination = Coordination(engine, "elected" if lock == "workers" else "single")
    committer = GroupCommitter(
        engine, DecisionRow.__table__, mode="inline", on_conflict=lambda row: Conflict("taken"),
        timeout=0.5, serialize=coordination.sqlite_writes,
    )  # fmt: skip
    if lock == "sqlite":
        holder = sqlite3.connect(str(tmp_path / "locked.db"), isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
    else:  # what another worker's reward write holds (a separate open file: its own lock)
        handle = open(f"{tmp_path / 'locked.db'}.writes", "ab")  # noqa: SIM115
        fcntl.flock(handle, fcntl.LOCK_EX)
    ticks: list[float] = []

    async def run() -> BaseException | None:
        async def tick() -> None:
            while True:
                ticks.append(time.perf_counter())
                await asyncio.sleep(0.01)

        ticker = asyncio.create_task(tick())
        try:
            await committer.write(_row("locked", policy_id))
        except BaseException as exc:  # noqa: BLE001 - the test inspects it
            return exc
        finally:
            ticker.cancel()
        return None

    started = time.perf_counter()
    error = asyncio.run(run())
    elapsed = time.perf_counter() - started
    if lock == "sqlite":
        holder.execute("ROLLBACK")
        holder.close()
    else:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()
    assert isinstance(error, DatabaseUnavailable) and error.status_code == 503
    assert 0.4 < elapsed < 1.5, elapsed
    gaps = np.diff(ticks)
    assert gaps.max() < 0.05, gaps.max()  # the loop never waited on the lock
    assert committer.retries > 10
    # and once the lock is gone the same committer writes
    asyncio.run(committer.write(_row("after", policy_id)))
    committer.stop()
    engine.dispose()
