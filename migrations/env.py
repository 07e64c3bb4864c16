"""Alembic environment: the URL comes from the Alembic config when a caller set one
(``caldec migrate``, the tests), else from ``Settings`` (``CALDEC_DATABASE_URL``)."""

from __future__ import annotations

from alembic import context
from sqlalchemy import pool

import caldec.service.auth.tables  # noqa: F401  (registers the tables on the metadata)
import caldec.service.bandits.tables  # noqa: F401
import caldec.service.inventory.tables  # noqa: F401
from caldec.service.core.db import Base, make_engine
from caldec.service.core.settings import Settings

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    return config.get_main_option("sqlalchemy.url") or Settings().database_url


def _run(**where: object) -> None:
    """Runs the migrations against a URL (offline, as SQL) or a connection."""
    context.configure(
        target_metadata=target_metadata, render_as_batch=True, compare_type=True, **where
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_offline() -> None:
    _run(url=_url(), literal_binds=True)


def run_migrations_online() -> None:
    url = _url()
    engine = make_engine(url) if url.startswith("sqlite") else None
    if engine is None:
        from sqlalchemy import create_engine

        engine = create_engine(url, poolclass=pool.NullPool)
    sqlite = url.startswith("sqlite")
    with engine.connect() as connection:
        if sqlite:
            # a batch migration recreates a table (copy, drop, rename): with foreign keys on,
            # dropping one that other rows refer to fails. They are off while it runs (outside
            # a transaction, as SQLite requires) and checked once it is done.
            connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
            connection.commit()
        _run(connection=connection)
        if sqlite:
            broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            connection.exec_driver_sql("PRAGMA foreign_keys=ON")
            connection.commit()
            if broken:
                raise RuntimeError(
                    f"the migration broke {len(broken)} foreign key(s): {broken[:5]}"
                )
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
