"""Signed webhooks: HMAC-SHA256 over ``"<timestamp>.<raw body>"`` with a shared secret.

The sender puts ``X-Caldec-Signature: t=<unix seconds>,v1=<hex digest>`` on the request
(the scheme of Stripe's webhooks). A request is accepted when some ``v1`` matches and ``t`` is
within the tolerance window of the server's clock, so a captured request cannot be replayed
later than that. ``sign`` makes the header, for senders and tests.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import time

HEADER = "X-Caldec-Signature"


def sign(secret: str, body: bytes, timestamp: int | None = None) -> str:
    """The header value for ``body`` at ``timestamp`` (now by default)."""
    t = int(time.time()) if timestamp is None else int(timestamp)
    digest = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={t},v1={digest}"


MAX_HEADER = 1024  # a real header is ~80 characters; a few v1 values for secret rotation
_TIMESTAMP = re.compile(r"^[0-9]{1,12}$")  # unix seconds until the year 33658
_DIGEST = re.compile(r"^[0-9a-f]{64}$")


def verify(
    secret: str, body: bytes, header: str | None, tolerance: float, now: float | None = None
) -> str | None:
    """``None`` when the signature is good, else the reason it is not (every malformed header
    has a reason: this never raises)."""
    if not header:
        return f"missing {HEADER} header"
    if len(header) > MAX_HEADER:
        return f"{HEADER} is longer than {MAX_HEADER} characters"
    fields: dict[str, list[str]] = {}
    for part in header.split(","):
        key, _, value = part.strip().partition("=")
        fields.setdefault(key, []).append(value.strip())
    stamps = fields.get("t", [])
    if len(stamps) != 1 or not _TIMESTAMP.match(stamps[0]):
        return f"{HEADER} has no valid t=<unix seconds>"
    t = int(stamps[0])
    current = time.time() if now is None else now
    if abs(current - t) > tolerance:
        return f"signature timestamp is outside the {tolerance:.0f} s tolerance window"
    expected = sign(secret, body, t).split("v1=", 1)[1].encode()
    digests = [v.encode() for v in fields.get("v1", []) if _DIGEST.match(v)]
    if not any(hmac.compare_digest(expected, v) for v in digests):
        return "signature does not match the body"
    return None
