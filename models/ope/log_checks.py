"""The checks every logged round passes before it is evaluated off-policy or imported, whatever
file it came from (dsjson, OBP arrays, OBD's CSV): finite numbers, actions in range,
propensities that are probabilities, distributions that sum to one, eligible sets within range
and without repeats, and the logged action inside its eligible set.

They are pure functions of the arrays and return the *first* bad round, so a refusal names one
line or row of the file (the service adds its own rules: event-id names, the policy's
``feature_bound`` and reward range).

>>> import numpy as np
>>> first_problem(
...     contexts=np.zeros((2, 1)), actions=np.array([0, 1]), rewards=np.zeros(2),
...     pscores=np.array([0.5, 2.0]), n_actions=2,
... )
(1, 'the logged propensity 2 must lie in (0, 1] (NaN: not logged)')
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from caldec.models.types import FloatArray

# how far a logged distribution may sum from 1 (float rounding of what the logger wrote)
SUM_TOLERANCE = 1e-6

Problem = tuple[int, str]


class _First:
    """The earliest bad round over several checks, with the message of the check that hit it."""

    def __init__(self) -> None:
        self.found: Problem | None = None

    def mask(self, bad: Any, why: Callable[[int], str]) -> None:
        hits = np.flatnonzero(bad)
        if hits.size:
            self.at(int(hits[0]), why)

    def at(self, i: int, why: Callable[[int], str]) -> None:
        if self.found is None or i < self.found[0]:
            self.found = (i, why(i))


def first_problem(
    *,
    contexts: FloatArray,
    actions: NDArray[np.int64],
    rewards: FloatArray,
    pscores: FloatArray,
    n_actions: int,
    positions: NDArray[np.int64] | None = None,
    eligible: Sequence[Sequence[int] | None] | None = None,
    action_dist: FloatArray | None = None,
    event_ids: Sequence[Any] | None = None,
) -> Problem | None:
    """``(round, what is wrong)`` for the first round that breaks a rule, or ``None``.

    ``pscores`` may be NaN (the propensity was not logged); an ``action_dist`` row (``(n, K)``,
    or OBP's ``(n, K, positions)``) that is NaN throughout is a distribution that was not
    logged (what ``caldec export`` writes for decisions older than logged propensities); any
    other row must hold probabilities that sum to 1 within ``SUM_TOLERANCE``, and put no mass
    outside the round's eligible set.
    """
    n = int(actions.shape[0])
    first = _First()
    flat = contexts.reshape(n, -1)
    first.mask(~np.isfinite(flat).all(axis=1), lambda i: "the context holds a non-finite value")
    first.mask(~np.isfinite(rewards), lambda i: f"the reward {float(rewards[i])!r} is not finite")
    first.mask(
        (actions < 0) | (actions >= n_actions),
        lambda i: f"action {int(actions[i])} is outside [0, {n_actions})",
    )
    bad_p = ~np.isnan(pscores) & ~((pscores > 0) & (pscores <= 1))
    first.mask(
        bad_p,
        lambda i: f"the logged propensity {pscores[i]:g} must lie in (0, 1] (NaN: not logged)",
    )
    if event_ids is not None:
        for i, e in enumerate(event_ids):
            if not isinstance(e, str):
                first.at(i, lambda i: f"the event id {event_ids[i]!r} is not text")
                break
    if eligible is not None:  # a set out of range or with repeats, before what it implies
        bad = _first_bad_eligible(eligible, actions, n_actions, None, first.found)
        if bad is not None:
            first.at(bad[0], lambda i: bad[1])
    if action_dist is not None:
        _check_dist(first, action_dist, actions, positions, n_actions)
    if positions is not None and (action_dist is None or action_dist.ndim != 3):
        first.mask(positions < 0, lambda i: f"position {int(positions[i])} is negative")
    if eligible is not None and action_dist is not None:
        mass = _first_bad_eligible(eligible, actions, n_actions, action_dist, first.found)
        if mass is not None:
            first.at(mass[0], lambda i: mass[1])
    return first.found


def _check_dist(
    first: _First,
    dist: FloatArray,
    actions: NDArray[np.int64],
    positions: NDArray[np.int64] | None,
    n_actions: int,
) -> None:
    n = int(actions.shape[0])
    if dist.ndim not in (2, 3) or dist.shape[:2] != (n, n_actions):
        expected = f"({n}, {n_actions}) or ({n}, {n_actions}, positions)"
        first.at(0, lambda i: f"action_dist has shape {dist.shape}, expected {expected}")
        return
    slots = 1 if dist.ndim == 2 else int(dist.shape[2])
    cube = dist.reshape(n, n_actions, slots)
    flat = cube.reshape(n, -1)
    unknown = np.isnan(flat).all(axis=1)
    finite = np.isfinite(flat).all(axis=1)
    first.mask(~unknown & ~finite, lambda i: "action_dist holds a non-finite value")
    known = ~unknown & finite
    with np.errstate(invalid="ignore"):
        outside = known & ((flat < 0) | (flat > 1)).any(axis=1)
        first.mask(
            outside,
            lambda i: f"action_dist holds {_outside(flat[i]):g}, outside [0, 1]",
        )
        sums = cube.sum(axis=1)  # (n, slots): each position's distribution over the actions
        off = known & (np.abs(sums - 1.0) > SUM_TOLERANCE).any(axis=1)
    first.mask(off, lambda i: f"action_dist sums to {_worst_sum(sums[i]):.9g}, not 1")
    if positions is not None and dist.ndim == 3:  # each round's slot must have its distribution
        first.mask(
            (positions < 0) | (positions >= slots),
            lambda i: f"position {int(positions[i])} is outside [0, {slots})",
        )


def _outside(row: FloatArray) -> float:
    return float(row[(row < 0) | (row > 1)][0])


def _worst_sum(sums: FloatArray) -> float:
    return float(sums[int(np.argmax(np.abs(sums - 1.0)))])


def _first_bad_eligible(
    eligible: Sequence[Sequence[int] | None],
    actions: NDArray[np.int64],
    n_actions: int,
    dist: FloatArray | None,
    found: Problem | None,
) -> Problem | None:
    """The first round (before ``found``'s) whose eligible set breaks a rule."""
    for i, listed in enumerate(eligible):
        if found is not None and found[0] <= i:
            return None
        if listed is None:
            continue
        why = _eligible_problem(listed, int(actions[i]), n_actions)
        if why is None and dist is not None:
            row = dist[i].reshape(n_actions, -1)
            if not np.isnan(row).all():
                mass = row[list(listed)].sum(axis=0)
                if (np.abs(mass - 1.0) > SUM_TOLERANCE).any():
                    why = "action_dist puts probability on actions outside the eligible set"
        if why is not None:
            return i, why
    return None


def _eligible_problem(listed: Sequence[Any], action: int, n_actions: int) -> str | None:
    if len(listed) == 0:
        return "the eligible set is empty"
    seen: set[int] = set()
    for j in listed:
        if isinstance(j, bool) or not isinstance(j, int | np.integer):
            return f"the eligible set holds {j!r}, not an action index"
        if not 0 <= j < n_actions:
            return f"the eligible set holds action {int(j)}, outside [0, {n_actions})"
        if int(j) in seen:
            return f"the eligible set lists action {int(j)} twice"
        seen.add(int(j))
    if action not in seen:
        return f"the logged action {action} is not in its eligible set"
    return None
