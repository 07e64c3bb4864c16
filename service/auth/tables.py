"""The API-key table: only a SHA-256 of each key's secret is stored."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Integer, String, false
from sqlalchemy.orm import Mapped, mapped_column

from caldec.service.core.db import Base, utcnow


class ApiKeyRow(Base):
    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_id: Mapped[str] = mapped_column(String(16), unique=True)
    secret_sha256: Mapped[str] = mapped_column(String(64))
    name: Mapped[str] = mapped_column(String(100))
    scopes: Mapped[list[str]] = mapped_column(JSON)
    policies: Mapped[Any] = mapped_column(JSON, nullable=True)  # None: every policy
    # inventory access is its own grant (migration 0009), limited to ``stores`` when set
    inventory: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    stores: Mapped[Any] = mapped_column(JSON, nullable=True)  # None: every store
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
