"""The one ``Settings`` object of the service, read from ``CALDEC_*`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Service configuration; every field can be set as ``CALDEC_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="CALDEC_", extra="ignore")

    database_url: str = "sqlite:///./caldec.db"
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    data_dir: Path = Path("./data")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["json", "text"] = "json"

    # open: no keys needed (local development, the default of `make run`); keys: API keys
    auth: Literal["open", "keys"] = "open"
    key_cache_seconds: float = Field(default=5.0, ge=0.0)
    webhook_secret: SecretStr | None = None  # set: webhooks must carry a valid signature
    webhook_tolerance_seconds: float = Field(default=300.0, gt=0.0)

    max_body_bytes: int = Field(default=1_048_576, ge=1024)
    max_batch_events: int = Field(default=1000, ge=1)

    # A stalled database becomes a 503 database_unavailable (with Retry-After) within this many
    # seconds: PostgreSQL's statement_timeout and lock_timeout, SQLite's busy timeout, and the
    # longest a decision waits for its group commit. Background work and the CLI wait longer.
    db_timeout_seconds: float = Field(default=2.0, gt=0.0, le=600.0)

    # Quotas: policies per database, the estimated memory of all policies' models together
    # (K * d^2 * 16 bytes each, the A and A^-1 stacks), and the model versions per policy that
    # keep their state blobs (older ones keep their row and metrics; start-up needs only the
    # newest). Pages of GET /policies and /versions hold at most page_limit items.
    max_policies: int = Field(default=1000, ge=1)
    max_model_bytes: int = Field(default=4 * 1024**3, ge=1024**2)
    keep_versions: int = Field(default=20, ge=1)
    page_limit: int = Field(default=100, ge=1, le=10_000)

    # Connections (service/connections.py): at most max_connections open per process (the
    # oldest idle one is closed to make room for a new one); a request's headers must arrive
    # within header_timeout_seconds and its body within body_timeout_seconds (408 otherwise).
    max_connections: int = Field(default=1000, ge=8)
    header_timeout_seconds: float = Field(default=10.0, gt=0.0)
    body_timeout_seconds: float = Field(default=30.0, gt=0.0)

    # Background work of the server (refits, snapshots, picking up versions made elsewhere).
    scheduler_interval_seconds: float = Field(default=1.0, ge=0.0)  # 0 turns the scheduler off
    sync_interval_seconds: float = Field(default=5.0, gt=0.0)
    snapshot_every: int = Field(default=10_000, ge=1)

    # Several processes on one database (service/coordination.py): single (one process learns
    # inline) or elected (one learner under a lock, the others load its published versions;
    # `caldec serve --workers N` sets it). publish_keep: published versions that keep blobs.
    coordination: Literal["single", "elected"] = "single"
    publish_keep: int = Field(default=20, ge=1)
    # How /choose-arm logs its decisions (service/group_commit.py): group commit on the event
    # loop (inline, what auto picks) or in a writer thread; off: one transaction per decision in
    # the thread pool.
    decision_log: Literal["auto", "inline", "thread", "off"] = "auto"
    decision_log_wait_ms: float = Field(default=2.0, ge=0.0, le=100.0)  # lets batches fill
    # POST /bench/parse: the load benchmark's ceiling (same body and model as /choose-arm)
    bench_endpoints: bool = False

    # Inventory ordering: the demand model artifact registered at start-up when the database has
    # none (from `caldec inventory train`), the shelf life L, and the planner's settings.
    inventory_model: Path | None = None
    inventory_shelf_life: int = Field(default=3, ge=1, le=60)  # see models/inventory/perishable.py
    inventory_candidates: int = Field(default=5000, ge=1)
    inventory_samples: int = Field(default=300, ge=1)
    inventory_calibration_fraction: float = Field(default=0.2, ge=0.0, le=0.9)
    inventory_optimizer: Literal["random_shooting", "cem"] = "random_shooting"
    # the server's worker refits the demand recalibrators after this many new outcomes (0: never)
    inventory_refit_every_n: int = Field(default=500, ge=0)

    # SQLite only: FULL fsyncs every commit (durable across power loss, not just kill -9).
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL"] = "FULL"
