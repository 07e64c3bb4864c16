"""The refit acceptance rule shared by every recalibrator refit.

[ours] A candidate recalibrator replaces the serving one unless it is worse on the held-out
(evaluation) data by more than ``tolerance``: ``candidate_error <= serving_error + tolerance``.
A tie keeps the candidate, so a refit on fresh data is not turned down for matching the old
fit; a positive tolerance absorbs the noise of a small evaluation part.
"""

from __future__ import annotations


def accept(candidate_error: float, serving_error: float, tolerance: float = 0.0) -> bool:
    """Whether a candidate with held-out error ``candidate_error`` replaces the serving one.

    >>> accept(0.10, 0.12), accept(0.12, 0.12), accept(0.13, 0.12), accept(0.13, 0.12, 0.01)
    (True, True, False, True)
    """
    return candidate_error <= serving_error + tolerance
