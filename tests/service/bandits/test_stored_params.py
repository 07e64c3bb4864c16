"""A policy stored by an older version, or under older rules, keeps serving; lifecycle changes
rewrite only their own key of its stored parameters."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, update
from sqlalchemy.orm import Session

from caldec.service.app import create_app
from caldec.service.bandits.tables import PolicyRow
from tests.service.bandits.test_api import choose, create
from tests.service.conftest import make_settings


def _stored(url: str, name: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
    engine = create_engine(url)
    try:
        with Session(engine) as session:
            if params is not None:
                session.execute(
                    update(PolicyRow).where(PolicyRow.name == name).values(params=params)
                )
                session.commit()
            row = session.query(PolicyRow).filter_by(name=name).one()
            return dict(row.params)
    finally:
        engine.dispose()


def test_an_older_stored_policy_keeps_serving_and_archiving_rewrites_only_its_flag(
    migrated_url: str,
) -> None:
    with TestClient(create_app(make_settings(migrated_url))) as client:
        create(client, "old", algorithm="linucb")
    stored = _stored(migrated_url, "old")
    for key in ("exploration", "thompson_draws", "calibration_window", "feature_bound"):
        del stored[key]  # parameters that did not exist yet
    # an unbounded default reward, as an older schema let through (today's rules refuse it),
    # a null range and a key a newer version wrote
    older = {**stored, "reward_window_seconds": 60.0, "default_reward": 2e12,
             "reward_range": None, "from_a_newer_version": 1}  # fmt: skip
    _stored(migrated_url, "old", older)
    with TestClient(create_app(make_settings(migrated_url))) as client:
        listed = client.get("/policies")
        assert listed.status_code == 200 and [p["status"] for p in listed.json()] == ["serving"]
        assert choose(client, "old")["arm"] in ("a", "b", "c")
        assert client.get("/policies/old/pending").status_code == 200
        assert client.post("/policies/old/archive").status_code == 200
        assert _stored(migrated_url, "old") == {**older, "archived": True}
        assert client.post("/policies/old/unarchive").status_code == 200
        assert client.delete("/policies/old/arms/a").status_code == 200
        assert _stored(migrated_url, "old") == {**older, "archived": False, "retired_arms": ["a"]}
        assert client.get("/policies").status_code == 200
