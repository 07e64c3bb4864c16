"""The one ``Settings`` object of the service, read from ``CALDEC_*`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# Bounds that keep an operator's setting from opening the door (issue 26): a webhook secret
# anyone could guess or brute-force, a revoked key cached for good, a signature that never
# goes stale. (RFC 2104 section 3: an HMAC key shorter than the hash's 32 bytes weakens it.)
MIN_WEBHOOK_SECRET_BYTES = 32
MAX_KEY_CACHE_SECONDS = 3600.0
MAX_WEBHOOK_TOLERANCE_SECONDS = 86_400.0


class SettingsError(ValueError):
    """Settings refused at start-up, in one line that names each ``CALDEC_*`` variable
    (``caldec`` prints it as ``caldec: error: <line>``, ``cli/failures.py``)."""


def _one_line(exc: ValidationError, prefix: str) -> str:
    parts = []
    for error in exc.errors():
        name = str(error["loc"][0]) if error["loc"] else ""
        field = Settings.model_fields.get(name)
        message = error["msg"].removeprefix("Value error, ")
        if field is not None and not _is_secret(field.annotation) and "input" in error:
            message = f"{message} (got {error['input']!r})"
        parts.append(f"{prefix}{name.upper()}: {message}" if name else message)
    return "invalid settings: " + "; ".join(parts)


class Settings(BaseSettings):
    """Service configuration; every field can be set as ``CALDEC_<FIELD>``.

    Every field carries a ``description``: ``settings_table()`` renders them as the README's
    configuration table, and ``tests/service/test_settings.py`` checks that the two agree.
    """

    model_config = SettingsConfigDict(env_prefix="CALDEC_", extra="ignore")

    database_url: str = Field(
        default="sqlite:///./caldec.db",
        description="SQLAlchemy URL of the database: a SQLite file, or PostgreSQL as "
        "`postgresql+psycopg://user@host:5432/db`.",
    )
    host: str = Field(default="127.0.0.1", description="Address that `caldec serve` binds to.")
    port: int = Field(
        default=8000, ge=1, le=65535, description="Port that `caldec serve` listens on."
    )
    data_dir: Path = Field(
        default=Path("./data"),
        description="Folder searched for datasets (bandit tables, Favorita files) after any "
        "`--data-dir`, and where `caldec` saves downloaded ones.",
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        default="info",
        description="Least severe level logged: `debug`, `info`, `warning` or `error`.",
    )
    log_format: Literal["auto", "json", "text"] = Field(
        default="auto",
        description="`json`: one JSON object per line; `text`: for humans; `auto`: text on a "
        "terminal, JSON otherwise (a container, a pipe, a file).",
    )

    blas_threads: int = Field(
        default=1,
        ge=1,
        le=256,
        description="Threads each numpy (OpenBLAS) call of the server may use. 1: the server "
        "answers many small requests at once, and more threads per call fight for the cores "
        "(`bench/hybrid_speed.py` on 2 cores, 4 clients: 143 disjoint decisions/s with 1, 108 "
        "with 2; one client alone, a hybrid decision is faster with 2).",
    )

    auth: Literal["open", "keys"] = Field(
        default="open",
        description="`open`: no API keys needed (local development, the default of `make run`); "
        "`keys`: every endpoint but `/healthz` and `/livez` needs an API key.",
    )
    # bounded (issue 26): an hour at most, or a revoked key would keep working for good; 0 (no
    # cache: every request asks the database) is the safest value of all, so it stays allowed
    key_cache_seconds: float = Field(
        default=5.0,
        ge=0.0,
        le=MAX_KEY_CACHE_SECONDS,
        description="How long a checked API key is cached: a revoked key stops working within "
        "this time.",
    )
    webhook_secret: SecretStr | None = Field(
        default=None,
        description="When set, every webhook must carry a valid `X-Caldec-Signature` "
        "(HMAC-SHA256 with this secret, at least 32 bytes).",
    )
    webhook_tolerance_seconds: float = Field(
        default=300.0,
        ge=1.0,
        le=MAX_WEBHOOK_TOLERANCE_SECONDS,
        description="Largest age of a webhook signature's timestamp; an older one gets 401.",
    )

    max_body_bytes: int = Field(
        default=1_048_576, ge=1024, description="Largest request body; a larger one gets 413."
    )
    max_reward_parts: int = Field(
        default=1000,
        ge=1,
        le=1_000_000,
        description="Reward messages (kept parts and late rewards) one event may hold; past it "
        "the webhook answers 409 quota_exceeded.",
    )
    max_batch_events: int = Field(
        default=1000, ge=1, description="Most events in one `POST /webhooks/reward` batch."
    )

    # A stalled database becomes a 503 database_unavailable (with Retry-After) within this many
    # seconds: PostgreSQL's statement_timeout and lock_timeout, SQLite's busy timeout, and the
    # longest a decision waits for its group commit. Background work and the CLI wait longer.
    db_timeout_seconds: float = Field(
        default=2.0,
        gt=0.0,
        le=600.0,
        description="Longest a request waits on the database before its 503 "
        "`database_unavailable` (PostgreSQL `statement_timeout` and `lock_timeout`, SQLite busy "
        "timeout, pool checkout, decision log); background work and the CLI wait longer.",
    )

    # Quotas: policies per database, the estimated memory of all policies' models together
    # (K * d^2 * 16 bytes each, the A and A^-1 stacks), and the model versions per policy that
    # keep their state blobs (older ones keep their row and metrics; start-up needs only the
    # newest). Pages of GET /policies and /versions hold at most page_limit items.
    max_policies: int = Field(
        default=1000,
        ge=1,
        description="Most policies per database; creating one more is 409 `quota_exceeded`.",
    )
    max_model_bytes: int = Field(
        default=4 * 1024**3,
        ge=1024**2,
        description="Memory budget (4 GiB) of all policies' `A` and `A^-1` stacks together "
        "(`16 K d^2` bytes a policy); creating a policy past it is 409 `quota_exceeded`.",
    )
    keep_versions: int = Field(
        default=20,
        ge=1,
        description="Model versions per policy that keep their state blobs (older ones keep "
        "their row and metrics).",
    )
    page_limit: int = Field(
        default=100,
        ge=1,
        le=10_000,
        description="Most items per page of `GET /policies` and `GET /policies/{name}/versions`.",
    )

    # Connections (service/core/connections.py): at most max_connections open per process (the
    # oldest idle one is closed to make room for a new one); a request's headers must arrive
    # within header_timeout_seconds and its body within body_timeout_seconds (408 otherwise).
    max_connections: int = Field(
        default=1000,
        ge=8,
        description="Most open connections per process; one more closes the longest-idle one.",
    )
    header_timeout_seconds: float = Field(
        default=10.0,
        gt=0.0,
        description="A request's headers must arrive within this time, else the connection is "
        "closed.",
    )
    body_timeout_seconds: float = Field(
        default=30.0, gt=0.0, description="A request's body must arrive within this time, else 408."
    )

    # Background work of the server (refits, snapshots, picking up versions made elsewhere).
    scheduler_interval_seconds: float = Field(
        default=1.0,
        ge=0.0,
        description="Period of the server's background pass (refits, snapshots, closing reward "
        "windows, learner election); 0 turns it off.",
    )
    sync_interval_seconds: float = Field(
        default=5.0,
        gt=0.0,
        description="How often a server picks up model versions stored by others (such as "
        "`caldec refit`).",
    )
    snapshot_every: int = Field(
        default=10_000,
        ge=1,
        description="Training rewards between stored snapshots of a policy's model.",
    )

    # Several processes on one database (service/core/coordination.py): single (one process learns
    # inline) or elected (one learner under a lock, the others load its published versions;
    # `caldec serve --workers N` sets it). publish_keep: published versions that keep blobs.
    coordination: Literal["single", "elected"] = Field(
        default="single",
        description="`single`: one process learns inline; `elected`: several processes on one "
        "database, one learner under a lock (`caldec serve --workers N` sets it).",
    )
    publish_keep: int = Field(
        default=20,
        ge=1,
        description="Published versions (elected mode) that keep their state blobs.",
    )
    # How /choose-arm logs its decisions (service/core/group_commit.py): group commit on the event
    # loop (inline) or in a writer thread; auto picks inline on SQLite and thread on PostgreSQL
    # (service.bandits.decision_log.decision_log_mode); off: one transaction per decision in
    # the thread pool.
    decision_log: Literal["auto", "inline", "thread", "off"] = Field(
        default="auto",
        description="How `/choose-arm` logs decisions: `inline` (group commit on the event "
        "loop, never waiting for a lock), `thread` (group commit in a writer thread), `off` (one "
        "transaction per decision); `auto`: `inline` on SQLite, `thread` on PostgreSQL.",
    )
    decision_log_wait_ms: float = Field(
        default=2.0,
        ge=0.0,
        le=100.0,
        description="How long a group commit waits after a batch's first row, to let it fill.",
    )
    # POST /bench/parse: the load benchmark's ceiling (same body and model as /choose-arm)
    bench_endpoints: bool = Field(
        default=False,
        description="Serve `POST /bench/parse`, the load benchmark's ceiling (the body and "
        "model of `/choose-arm`, no work).",
    )

    # Inventory ordering: the demand model artifact registered at start-up when the database has
    # none (from `caldec inventory train`), the shelf life L, and the planner's settings.
    inventory_model: Path | None = Field(
        default=None,
        description="Demand-model artifact (from `caldec inventory train`) registered at "
        "start-up when the database has none; without either, `POST /order` is 409 "
        "`no_demand_model`.",
    )
    inventory_shelf_life: int = Field(
        default=3,
        ge=1,
        le=60,
        description="Shelf life L of ordered units, in days (see "
        "`models/inventory/perishable.py`); `/order` takes L inventory counts.",
    )
    inventory_candidates: int = Field(
        default=5000, ge=1, description="Order sequences the planner scores for each order."
    )
    inventory_samples: int = Field(
        default=300, ge=1, description="Monte Carlo demand samples that score each sequence."
    )
    inventory_calibration_fraction: float = Field(
        default=0.2,
        ge=0.0,
        le=0.9,
        description="Share of orders (by hash of the event id) held out to refit the demand "
        "recalibrators.",
    )
    inventory_optimizer: Literal["auto", "random_shooting", "cem", "policy", "combined"] = Field(
        default="auto",
        description="The planner's optimiser: `auto` (`random_shooting` for the paper's "
        "MC-dropout model, `combined` for a count-gbm model), `random_shooting` (the paper's), "
        "`cem`, `policy` (closed-loop order-up-to rules searched on the scenarios) or "
        "`combined` (both on the same scenarios, the better plan; docs/table2/count).",
    )
    # the server's worker refits the demand recalibrators after this many new outcomes (0: never)
    inventory_refit_every_n: int = Field(
        default=500,
        ge=0,
        description="The server refits the demand recalibrators after this many new sales "
        "outcomes; 0: never.",
    )

    # SQLite only: FULL fsyncs every commit (durable across power loss, not just kill -9).
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL"] = Field(
        default="FULL",
        description="SQLite's `synchronous` pragma (`OFF`, `NORMAL` or `FULL`): `FULL` fsyncs "
        "every commit (durable across power loss, not just `kill -9`).",
    )

    # Quotas per policy and bounded growth (service/bandits/evaluation_jobs.py, versions.py):
    # unfinished evaluations per policy, an evaluation's time limit, and the budget of every
    # model-version blob in the database (versions whose model did not change store none).
    max_evaluations_per_policy: int = Field(
        default=20,
        ge=1,
        le=10_000,
        description="Most unfinished (queued or running) evaluations per policy; one more is "
        "409 `quota_exceeded`.",
    )
    evaluation_timeout_seconds: float = Field(
        default=3600.0,
        gt=0.0,
        le=7 * 86400.0,
        description="Longest an evaluation may run; past it, it fails with an error saying it "
        "timed out.",
    )
    max_blob_bytes: int = Field(
        default=2 * 1024**3,
        ge=1024**2,
        description="Budget (2 GiB) of the model versions' stored blobs (states and "
        "recalibrators) in the database; a version that would exceed it is 409 "
        "`quota_exceeded` and writes nothing.",
    )

    def __init__(self, **values: Any) -> None:
        try:
            super().__init__(**values)
        except ValidationError as exc:
            prefix = str(self.model_config.get("env_prefix", ""))
            raise SettingsError(_one_line(exc, prefix)) from None

    @field_validator("webhook_secret")
    @classmethod
    def _secret_long_enough(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None and len(value.get_secret_value().encode()) < MIN_WEBHOOK_SECRET_BYTES:
            raise ValueError(
                f"a webhook secret must be at least {MIN_WEBHOOK_SECRET_BYTES} bytes: unset the "
                "variable to turn signing off, or give a longer secret (`openssl rand -hex 32`)"
            )
        return value


def _is_secret(annotation: Any) -> bool:
    return annotation is SecretStr or SecretStr in get_args(annotation)


def _render_default(name: str) -> str:
    field = Settings.model_fields[name]
    if _is_secret(field.annotation):
        return "(secret)"  # never show a secret's value, not even its default
    value = field.get_default(call_default_factory=True)
    if value is None:
        return "unset"
    if isinstance(value, bool):
        text = str(value).lower()
    elif isinstance(value, Path):
        text = value.as_posix()
        if not value.is_absolute() and not text.startswith("."):
            text = f"./{text}"  # Path("./data") prints as "data"
    else:
        text = str(value)
    return f"`{text}`"


def settings_table() -> str:
    """The README's configuration table: one row per ``Settings`` field, in declaration order.

    A secret's default is never shown. The README holds this text between its
    ``<!-- settings:start -->`` and ``<!-- settings:end -->`` lines; regenerate it with ``python
    -c "from caldec.service.core.settings import settings_table; print(settings_table())"``.
    """
    prefix = str(Settings.model_config.get("env_prefix", ""))
    lines = ["| variable | default | description |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        description = (field.description or "").replace("|", "\\|")
        lines.append(f"| `{prefix}{name.upper()}` | {_render_default(name)} | {description} |")
    return "\n".join(lines)
