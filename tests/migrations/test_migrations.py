from __future__ import annotations

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, inspect

import caldec.service.bandits.tables  # noqa: F401  (registers the tables)
import caldec.service.inventory.tables  # noqa: F401
from caldec.service.db import Base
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
    from sqlalchemy.orm import Session

    from caldec.models.persistence import encode_state
    from caldec.service.bandits.runtime import load_runtime
    from caldec.service.bandits.tables import ModelVersionRow, PolicyRow
    from caldec.service.bandits.versions import initial_version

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
        session.add(version)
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
        assert session.query(ModelVersionRow).one().recalibrator is None
    engine.dispose()
