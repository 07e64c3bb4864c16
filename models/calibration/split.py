"""Deterministic held-out split of events (Algorithm 1's D_train / D_cal).

[ours] An event belongs to the calibration set when the first 8 bytes of
``sha256(policy ":" event_id)``, read as a fraction of 2^64, fall below the policy's
calibration fraction. The split needs no state, is the same in every process and on every
replay, and cannot be steered by the order in which events arrive. A second, independent
hash (salted ``"eval"``) splits the calibration set into the part the recalibrator is fit on
and the part its calibration error is measured on.
"""

from __future__ import annotations

import hashlib


def hash_fraction(*parts: str) -> float:
    """A uniform number in [0, 1) determined by ``parts``.

    >>> 0.0 <= hash_fraction("banner", "e1") < 1.0
    True
    """
    digest = hashlib.sha256(":".join(parts).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def in_calibration_set(policy: str, event_id: str, fraction: float) -> bool:
    return fraction > 0.0 and hash_fraction(policy, event_id) < fraction


def in_evaluation_part(policy: str, event_id: str, eval_fraction: float) -> bool:
    """Whether a calibration event is kept out of the recalibrator's fit to measure it."""
    return hash_fraction("eval", policy, event_id) < eval_fraction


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
