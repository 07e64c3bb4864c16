"""What the sync and async clients share: a request (``Call``), the typed
answers, the errors, webhook signing and the retry rule. Nothing here does I/O."""

from __future__ import annotations

import hashlib
import hmac
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

SIGNATURE_HEADER = "X-Caldec-Signature"
RETRY_STATUSES = frozenset({408, 429, 502, 503, 504})


@dataclass(frozen=True)
class Call:
    """One HTTP request. ``idempotent``: sending it twice has the effect of sending it once
    (a GET, or a write the server deduplicates by event id), so it may be retried."""

    method: str
    path: str
    json: Any = None
    params: dict[str, Any] | None = None
    idempotent: bool = False
    signed: bool = False


@dataclass(frozen=True)
class ArmScore:
    arm: str
    mean: float
    std: float
    ucb: float
    probability: float | None = None
    expected: float | None = None
    forecast_std: float | None = None


@dataclass(frozen=True)
class Decision:
    """A ``/choose-arm`` answer: the arm, its probability (the propensity), every score."""

    event_id: str
    arm: str
    probability: float
    model_version: int
    scores: list[ArmScore]
    replayed: bool = False  # the stored answer of a retry (nothing decided or logged twice)


@dataclass(frozen=True)
class RewardResult:
    event_id: str
    status: str  # recorded | pending | late | duplicate
    used_for: str | None
    policy: str | None = None  # the event's policy (event ids are unique per policy)


@dataclass(frozen=True)
class RewardAck:
    accepted: int
    duplicates: int
    late: int
    results: list[RewardResult] = field(default_factory=list)


class CaldecError(Exception):
    """An answer other than 2xx: ``status``, and the server's ``type`` and ``detail``."""

    def __init__(self, status: int, type_: str, detail: str) -> None:
        super().__init__(f"{status} {type_}: {detail}")
        self.status, self.type, self.detail = status, type_, detail


class BadRequest(CaldecError):
    """A 4xx without a class of its own."""


class Unauthorized(CaldecError):
    """401: no key, a wrong key, or a bad webhook signature."""


class Forbidden(CaldecError):
    """403: the key lacks the scope or the policy."""


class NotFound(CaldecError):
    """404: an unknown policy, event, arm or job."""


class Conflict(CaldecError):
    """409: the name or event id is taken (by another request), or the state forbids it."""


class PayloadTooLarge(CaldecError):
    """413."""


class InvalidInput(CaldecError):
    """422: the body or a parameter is invalid; nothing was written."""


class Unavailable(CaldecError):
    """503: the database or the policy cannot answer now (retried for idempotent calls)."""


class ServerError(CaldecError):
    """Another 5xx."""


class ConnectionFailed(CaldecError):
    """No answer at all (refused, reset, timed out), after the retries."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(0, "connection_failed", f"no answer from {url}: {reason}")

    def __str__(self) -> str:  # no status to show: the server never answered
        return f"connection_failed: {self.detail}"


_BY_STATUS: dict[int, type[CaldecError]] = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: InvalidInput,
    503: Unavailable,
}


def error_of(response: Any) -> CaldecError:
    """The typed error of an httpx response that is not 2xx (its body read)."""
    try:
        body: Any = response.json()
    except ValueError:  # an HTML page from a proxy, say
        body = response.text
    return error_for(response.status_code, body)


def error_for(status: int, body: Any) -> CaldecError:
    """The typed error of a non-2xx answer (its ``{"type", "detail"}`` body)."""
    type_, detail = "http_error", str(body)[:500]
    if isinstance(body, dict) and "type" in body:
        type_, detail = str(body["type"]), str(body.get("detail", ""))
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else BadRequest)
    return cls(status, type_, detail)


def sign(secret: str, body: bytes, timestamp: int | None = None) -> str:
    """``X-Caldec-Signature`` for ``body``: ``t=<unix seconds>,v1=<hex HMAC-SHA256 of
    "<t>.<body>">`` (the server's ``service/core/signatures.py``)."""
    t = int(time.time()) if timestamp is None else int(timestamp)
    digest = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={t},v1={digest}"


def retry_delay(attempt: int, backoff: float, retry_after: str | None) -> float:
    """Seconds before retry ``attempt`` (1, 2, ...): the server's ``Retry-After`` when it sent
    one (at most 30 s), else ``backoff * 2^(attempt-1)``."""
    if retry_after is not None:
        try:
            return min(max(float(retry_after), 0.0), 30.0)
        except ValueError:
            pass
    return float(backoff * 2 ** (attempt - 1))


def new_event_id() -> str:
    """A client-made event id, so that a retried ``/choose-arm`` is the same request."""
    return uuid.uuid4().hex


_SCORE_FIELDS = frozenset(ArmScore.__dataclass_fields__)  # a newer server's extra fields: ignored


def decision(body: dict[str, Any], replayed: bool) -> Decision:
    return Decision(
        event_id=body["event_id"],
        arm=body["arm"],
        probability=float(body["probability"]),
        model_version=int(body["model_version"]),
        scores=[
            ArmScore(**{k: v for k, v in score.items() if k in _SCORE_FIELDS})
            for score in body["scores"]
        ],
        replayed=replayed,
    )


def reward_ack(body: dict[str, Any]) -> RewardAck:
    return RewardAck(
        accepted=int(body["accepted"]),
        duplicates=int(body["duplicates"]),
        late=int(body.get("late", 0)),
        results=[
            RewardResult(r["event_id"], r["status"], r.get("used_for"), r.get("policy"))
            for r in body.get("results", [])
        ],
    )


def without_none(**values: Any) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}
