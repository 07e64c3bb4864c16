"""Model versions that change no model store no blob (they point at the stored one), pruning
keeps what a kept version points at, and the database's blob budget (issue 26)."""

from __future__ import annotations

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from caldec.service.app import create_app
from caldec.service.bandits import blobs
from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
from tests.service.bandits.test_api import ARMS, assert_error, choose, create, row_counts
from tests.service.bandits.test_quotas import (
    PROBE,
    _blob_bytes,
    _feed,
    _ok,
    _probe,
    _refit_accepted,
    _versions,
    _without,
)
from tests.service.conftest import make_settings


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
        prior, refit = _refit_accepted(client, "p")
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
        blobs.prune_blobs(session, policy_id, 4, 1, reason="publish")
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


def test_a_refit_over_the_blob_budget_is_refused_and_kept_as_an_attempt(migrated_url: str) -> None:
    """An accepted candidate whose version would pass CALDEC_MAX_BLOB_BYTES is a 409 and
    stores no version, and the attempt is stored, not adopted, saying why."""
    import numpy as np

    d = 120  # 3 arms: a state of about 690 KB; a second one would pass 1 MiB
    settings = make_settings(migrated_url, max_blob_bytes=1024**2)
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(3, d)) / np.sqrt(d)
    with TestClient(create_app(settings)) as client:
        body = {"name": "big", "algorithm": "callinucb", "arms": ARMS, "n_features": d,
                "estimate_noise": False, "refit_every_n": 10**6}  # fmt: skip
        _ok(client.post("/policies", json=body), 201)
        events = []
        for i in range(300):
            x = rng.normal(size=d)
            out = choose(client, "big", x.tolist(), event_id=f"big-{i}")
            reward = float(x @ theta[ARMS.index(out["arm"])] + 0.1 * rng.normal())
            events.append({"event_id": out["event_id"], "reward": reward})
        _ok(client.post("/webhooks/reward", json={"events": events}))
        refused = client.post("/policies/big/refit")
        assert_error(refused, 409, "quota_exceeded")
        (attempt,) = _ok(client.get("/policies/big/refits"))
        assert not attempt["accepted"] and attempt["model_version"] == 1
        assert attempt["metrics"]["accepted"]  # the candidate passed the held-out check
        assert "CALDEC_MAX_BLOB_BYTES" in attempt["metrics"]["not_stored"]
        assert [v["version"] for v in _ok(client.get("/policies/big/versions"))] == [1]
        assert _ok(client.get("/policies/big"))["model_version"] == 1
