"""Numbers determined by an event id: a uniform fraction (``hash_fraction``, behind the held-out
splits of ``models.calibration.split``) and 64-bit seeds (``event_seed``, ``tie_break_seed``),
the same in every process and on every replay."""

from __future__ import annotations

import hashlib


def hash_fraction(*parts: str) -> float:
    """A uniform number in [0, 1) determined by ``parts``.

    >>> 0.0 <= hash_fraction("banner", "e1") < 1.0
    True
    """
    digest = hashlib.sha256(":".join(parts).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def event_seed(salt: str | int, event_id: str) -> int:
    """A 64-bit seed determined by ``salt`` and ``event_id``: the first 8 bytes of
    ``sha256(salt ":" event_id)`` read big-endian.

    >>> event_seed("order", "e1") == event_seed("order", "e1") != event_seed("order", "e2")
    True
    """
    return int.from_bytes(hashlib.sha256(f"{salt}:{event_id}".encode()).digest()[:8], "big")


def tie_break_seed(event_id: str, seed: int) -> int:
    """Seed of the generator that breaks ties between equal scores for one event.

    [ours] It depends on the event and the policy's ``seed`` only, not on the policy's name,
    so two policies shown the same event ids break their ties alike (paired comparisons).
    """
    return event_seed(seed, event_id)
