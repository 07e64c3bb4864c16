from __future__ import annotations

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, insert, inspect

import caldec.service.bandits.tables  # noqa: F401  (registers the tables)
import caldec.service.inventory.tables  # noqa: F401
from caldec.service.core.db import Base
from caldec.service.migrate import alembic_config, upgrade

TABLES = {
    "policies",
    "decisions",
    "rewards",
    "model_versions",
    "demand_models",
    "evaluations",
    "orders",
    "sales_outcomes",
    "api_keys",
    "reward_messages",
    "refit_attempts",
    "alembic_version",
}


def test_upgrade_head_on_an_empty_database_creates_every_table(database_url: str) -> None:
    upgrade(database_url)
    engine = create_engine(database_url)
    assert set(inspect(engine).get_table_names()) == TABLES
    engine.dispose()


def test_autogenerate_finds_no_difference_from_the_tables(database_url: str) -> None:
    upgrade(database_url)
    engine = create_engine(database_url)
    with engine.connect() as conn:
        diff = compare_metadata(
            MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata
        )
    engine.dispose()
    assert diff == []


def test_downgrade_to_base_and_back(database_url: str) -> None:
    config = alembic_config(database_url)
    command.upgrade(config, "head")
    command.downgrade(config, "base")
    engine = create_engine(database_url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    command.upgrade(config, "head")


def test_upgrade_is_idempotent(database_url: str) -> None:
    upgrade(database_url)
    upgrade(database_url)


def test_0005_gives_stored_callinucb_policies_the_new_parameters_and_drops_old_recalibrators(
    database_url: str,
) -> None:
    """A CalLinUCB policy stored before migration 0005 (old parameters, a recalibrator fit to the
    posterior of the mean) loads after the upgrade, as LinUCB until its next refit."""
    from sqlalchemy import text
    from sqlalchemy.orm import Session

    from caldec.models.persistence import encode_state
    from caldec.service.bandits.runtime import load_runtime
    from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
    from caldec.service.bandits.versions import initial_version
    from caldec.service.core.db import utcnow

    config = alembic_config(database_url)
    command.upgrade(config, "0004")
    old_params = {
        "alpha": 1.0, "ridge": 1.0, "estimate_noise": False, "refactor_every": 256,
        "calibration": "holdout", "calibration_fraction": 0.2, "recalibrator": "isotonic",
        "per_arm": False, "min_calibration_points": 30, "quantile_clip": 1e-4, "seed": 0,
    }  # fmt: skip
    old_recalibrator = {"global": {"kind": "isotonic", "knots_x": [0.0, 0.1, 1.0],
                                   "knots_y": [0.0, 0.9, 1.0], "n_points": 500}}  # fmt: skip
    engine = create_engine(database_url)
    with Session(engine) as session:
        policy = PolicyRow(
            name="old", algorithm="callinucb", arms=["a", "b"], n_features=2, params=old_params
        )
        session.add(policy)
        session.flush()
        version = initial_version(policy)
        version.recalibrator = encode_state(old_recalibrator)
        # the row as revision 0004 had it (later columns, such as 0009's blob_version, not yet)
        columns = ("policy_id", "version", "reason", "state", "recalibrator", "log_position",
                   "n_calibration", "refit_mark", "metrics", "created_at")  # fmt: skip
        row = {c: getattr(version, c) for c in columns}
        row.update(log_position=row["log_position"] or 0, n_calibration=0, refit_mark=0)
        row.update(metrics=row["metrics"] or {}, created_at=row["created_at"] or utcnow())
        session.execute(insert(ModelVersionRow.__table__), [row])
        session.commit()
    command.upgrade(config, "head")
    with Session(engine) as session:
        policy = session.query(PolicyRow).one()
        assert policy.params["reward_type"] == "continuous"
        assert policy.params["score"] == "quantile"
        assert policy.params["calibration"] == "holdout"  # what it had stays
        runtime = load_runtime(session, policy)
        assert not runtime.model.is_recalibrated()  # the old recalibrator is not used
    command.downgrade(config, "0004")
    with Session(engine) as session:
        assert "reward_type" not in session.query(PolicyRow).one().params
        recalibrators = session.execute(text("SELECT recalibrator FROM model_versions")).all()
        assert [r for (r,) in recalibrators] == [None]
    engine.dispose()


def test_0010_writes_in_the_parameters_an_older_policy_was_read_with(database_url: str) -> None:
    """A policy stored before ``estimate_noise`` and ``calibration_fraction`` (or with nulls
    there) was served with False and 0.0: after the upgrade it names them, and reads as it was
    served; a policy that named them keeps its values, through a downgrade too."""
    from sqlalchemy.orm import Session

    from caldec.service.bandits.tables import PolicyRow

    config = alembic_config(database_url)
    command.upgrade(config, "0009")
    rows = {
        "bare": ("callinucb", {"alpha": 2.0}),
        "nulls": ("linucb", {"estimate_noise": None, "calibration_fraction": None}),
        "named": ("callinucb", {"estimate_noise": True, "calibration_fraction": 0.3}),
    }
    engine = create_engine(database_url)
    with Session(engine) as session:
        for name, (algorithm, params) in rows.items():
            session.add(PolicyRow(
                name=name, algorithm=algorithm, arms=["a", "b"], n_features=2, params=params
            ))  # fmt: skip
        session.commit()
    command.upgrade(config, "head")
    expected = {"bare": (False, 0.0), "nulls": (False, 0.0), "named": (True, 0.3)}
    for revision in ("head", "0009"):  # the downgrade leaves the written values
        if revision != "head":
            command.downgrade(config, revision)
        with Session(engine) as session:
            for policy in session.query(PolicyRow):
                stored = (policy.params["estimate_noise"], policy.params["calibration_fraction"])
                read = (policy.config.estimate_noise, policy.config.calibration_fraction)
                assert stored == read == expected[policy.name], policy.name
                assert policy.name != "bare" or policy.params["alpha"] == 2.0  # the rest stays
    engine.dispose()


def test_0011_lists_the_refits_stored_before_as_accepted_attempts(database_url: str) -> None:
    from sqlalchemy.orm import Session

    from caldec.service.bandits.tables import ModelVersionRow, PolicyRow, RefitAttemptRow

    config = alembic_config(database_url)
    command.upgrade(config, "0010")
    engine = create_engine(database_url)
    with Session(engine) as session:
        policy = PolicyRow(name="p", algorithm="callinucb", arms=["a"], n_features=1, params={})
        session.add(policy)
        session.flush()
        for version, reason in ((1, "initial"), (2, "refit"), (3, "snapshot"), (4, "refit")):
            session.add(ModelVersionRow(
                policy_id=policy.id, version=version, reason=reason, state=b"",
                log_position=10 * version, n_calibration=version, refit_mark=0,
                metrics={"calibration_error_after": version / 10},
            ))  # fmt: skip
        session.commit()
    command.upgrade(config, "head")
    with Session(engine) as session:
        attempts = session.query(RefitAttemptRow).order_by(RefitAttemptRow.id).all()
        assert [(a.model_version, a.accepted, a.log_position) for a in attempts] == [
            (2, True, 20), (4, True, 40),
        ]  # fmt: skip
        assert attempts[1].metrics == {"calibration_error_after": 0.4}
    engine.dispose()
    command.downgrade(config, "0010")
    assert "refit_attempts" not in inspect(create_engine(database_url)).get_table_names()


def test_0009_keeps_rows_makes_event_ids_per_policy_and_keeps_old_keys_inventory(
    database_url: str,
) -> None:
    """Rows logged before migration 0009 stay; afterwards a second policy may reuse an event id
    (but its own policy may not), orders are scoped by store, and a key made before it keeps
    inventory access exactly when it was not limited to policies."""
    from sqlalchemy import text
    from sqlalchemy.exc import IntegrityError

    config = alembic_config(database_url)
    command.upgrade(config, "0008")
    engine = create_engine(database_url)
    now = "2026-12-01 00:00:00"
    with engine.begin() as conn:
        for pid, name in ((1, "alpha"), (2, "beta")):
            conn.execute(
                text(
                    "INSERT INTO policies (id, name, algorithm, arms, n_features, params, "
                    "created_at) VALUES (:id, :name, 'linucb', '[\"a\"]', 1, '{}', :now)"
                ),
                {"id": pid, "name": name, "now": now},
            )
        conn.execute(
            text(
                "INSERT INTO decisions (event_id, policy_id, context, arm, arm_index, scores, "
                "model_version, is_calibration, created_at) VALUES ('e1', 1, '[0.5]', 'a', 0, "
                "'[]', 1, false, :now)"
            ),
            {"now": now},
        )
        conn.execute(
            text(
                "INSERT INTO orders (event_id, item, store, day, inventory, planner, forecast, "
                "order_quantity, expected, is_calibration, created_at) VALUES ('o1', 'milk', "
                "'s1', '2026-12-01', '[]', 'heuristic', '{}', 3, '{}', false, :now)"
            ),
            {"now": now},
        )
        # rows that refer to them: SQLite's table rebuild must keep them (foreign keys)
        conn.execute(
            text(
                "INSERT INTO rewards (decision_id, policy_id, reward, created_at, source) "
                "VALUES (1, 1, 1.5, :now, 'webhook')"
            ),
            {"now": now},
        )
        conn.execute(
            text(
                "INSERT INTO reward_messages (decision_id, policy_id, reward_key, reward, kind, "
                "created_at) VALUES (1, 1, 'r1', 0.5, 'late', :now)"
            ),
            {"now": now},
        )
        conn.execute(
            text(
                "INSERT INTO sales_outcomes (order_id, demand, sales, waste, stockouts, "
                "created_at) VALUES (1, 3, 3, 0, 0, :now)"
            ),
            {"now": now},
        )
        for key_id, policies in (("k_all", None), ("k_alpha", '["alpha"]')):
            conn.execute(
                text(
                    "INSERT INTO api_keys (key_id, secret_sha256, name, scopes, policies, "
                    "created_at) VALUES (:k, 'x', :k, '[\"admin\"]', :p, :now)"
                ),
                {"k": key_id, "p": policies, "now": now},
            )
    command.upgrade(config, "head")
    insert = text(
        "INSERT INTO decisions (event_id, policy_id, context, arm, arm_index, scores, "
        "model_version, is_calibration, created_at) VALUES ('e1', :pid, '[0.5]', 'a', 0, '[]', "
        "1, false, :now)"
    )
    with engine.begin() as conn:
        assert conn.scalar(text("SELECT count(*) FROM decisions")) == 1
        assert conn.scalar(text("SELECT scope FROM orders WHERE event_id = 'o1'")) == "s1"
        grants = dict(conn.execute(text("SELECT key_id, inventory FROM api_keys")).all())
        assert {k: bool(v) for k, v in grants.items()} == {"k_all": True, "k_alpha": False}
        conn.execute(insert, {"pid": 2, "now": now})  # another policy may use the id
    try:
        with engine.begin() as conn:
            conn.execute(insert, {"pid": 1, "now": now})  # its own policy may not
        raise AssertionError("a policy reused one of its own event ids")
    except IntegrityError:
        pass
    with engine.begin() as conn:
        assert conn.scalar(text("SELECT count(*) FROM rewards")) == 1
        assert conn.scalar(text("SELECT count(*) FROM reward_messages")) == 1
        assert conn.scalar(text("SELECT count(*) FROM sales_outcomes")) == 1
    # downgrading: refused while an id is shared by two policies, then pointers get copies
    with pytest.raises(RuntimeError, match="several policies"):
        command.downgrade(config, "0008")
    version = text(
        "INSERT INTO model_versions (policy_id, version, reason, state, log_position, "
        "n_calibration, refit_mark, metrics, created_at, blob_version) VALUES (1, :v, 'x', :s, "
        "0, 0, 0, '{}', :now, :b)"
    )
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM decisions WHERE policy_id = 2"))
        conn.execute(version, {"v": 1, "s": b"blob", "now": now, "b": None})
        conn.execute(version, {"v": 2, "s": b"", "now": now, "b": 1})
    command.downgrade(config, "0008")
    with engine.begin() as conn:
        states = conn.execute(text("SELECT version, state FROM model_versions")).all()
        assert sorted((v, bytes(s)) for v, s in states) == [(1, b"blob"), (2, b"blob")]
        assert conn.scalar(text("SELECT count(*) FROM rewards")) == 1
    engine.dispose()
