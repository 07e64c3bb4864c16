"""Alembic migrations of caldec's database (run them with ``caldec migrate``)."""
