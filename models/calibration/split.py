"""Deterministic held-out split of events (Algorithm 1's D_train / D_cal).

[ours] An event belongs to the calibration set when the first 8 bytes of
``sha256(policy ":" event_id)``, read as a fraction of 2^64, fall below the policy's
calibration fraction. The split needs no state, is the same in every process and on every
replay, and cannot be steered by the order in which events arrive. A second, independent
hash (salted ``"eval"``) splits the calibration set into the part the recalibrator is fit on
and the part its calibration error is measured on.
"""

from __future__ import annotations

from caldec.models.events import hash_fraction


def in_calibration_set(policy: str, event_id: str, fraction: float) -> bool:
    return fraction > 0.0 and hash_fraction(policy, event_id) < fraction


def in_evaluation_part(policy: str, event_id: str, eval_fraction: float) -> bool:
    """Whether a calibration event is kept out of the recalibrator's fit to measure it."""
    return hash_fraction("eval", policy, event_id) < eval_fraction
