"""How a policy turns its scores into a decision, and the probability of that decision.

Every decision carries the probability with which the policy chose its arm (the *propensity*),
so that any other policy can be evaluated on the log afterwards (``models.ope``). Four rules,
each over the arms eligible for the request:

* ``ucb``: the arm with the largest bound; ties are broken uniformly at random, so the
  probability is 1 or one over the number of tied arms (the tie share). LinUCB's and
  CalLinUCB's own rule, unchanged.
* ``epsilon``: with probability ``epsilon`` an eligible arm uniformly at random, otherwise the
  ``ucb`` choice: ``p(a) = (1 - epsilon) greedy(a) + epsilon / K_eligible``. Exact.
* ``softmax``: ``p(a) proportional to exp(ucb_a / temperature)`` over the bound (the temperature
  is in reward units). Exact.
* ``thompson``: play the arm whose draw from the posterior of its mean reward is the largest.
  For CalLinUCB the draws come from the *recalibrated* forecast
  (``CalLinUCB.thompson_draws``): an arm whose forecasts the recalibrator found too narrow is
  drawn from a wider posterior. Each arm's draw is a non-decreasing map of its own standard
  normal, so the probability that arm ``a`` wins is a one-dimensional integral,
  ``E_z[prod_{b != a} P(draw_b < draw_a(z))]``, computed by Gauss-Hermite quadrature
  (``thompson_exact``, exact up to quadrature error). Where draws can tie (calibrated 0/1
  rewards, whose map may be flat) or there are more than ``EXACT_MAX_ARMS`` arms, it is a
  Monte-Carlo estimate over ``draws`` draws seeded by the event, the played draw among them
  (at least ``1 / draws``; standard error ``sqrt(p (1 - p) / draws)``).

Randomness comes from a generator made per event (``ServingRules.tie_breaker``), so a decision
and its probability are the same on every replay of the log.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from caldec.models.bandits.exploration_kernels import softmax_pick, thompson_pick, wins
from caldec.models.bandits.linucb import ArmScores, ThompsonTransform
from caldec.models.bandits.quadrature import IDENTITY_NODES, PHI_U, U_GRID, U_STEP, WEIGHTS
from caldec.models.bandits.recalibration import Z_GRID
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

ExplorationKind = Literal["ucb", "epsilon", "softmax", "thompson"]
KINDS: tuple[str, ...] = ("ucb", "epsilon", "softmax", "thompson")
Generator = np.random.Generator | Callable[[], np.random.Generator]

# ties of the bound, relative to its size (the same tolerance as LinUCB.select)
TIE_TOLERANCE = 1e-12


@dataclass(frozen=True)
class Exploration:
    """A policy's exploration rule and its settings (validated when made)."""

    kind: ExplorationKind = "ucb"
    epsilon: float = 0.1
    temperature: float = 1.0
    draws: int = 1000  # thompson: Monte-Carlo draws behind each probability

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ModelInputError(f"exploration must be one of {', '.join(KINDS)}")
        if not (math.isfinite(self.epsilon) and 0.0 <= self.epsilon <= 1.0):
            raise ModelInputError("epsilon must be in [0, 1]")
        if not (math.isfinite(self.temperature) and self.temperature > 0.0):
            raise ModelInputError("temperature must be finite and positive")
        if not 1 <= self.draws <= 1_000_000:
            raise ModelInputError("draws must be in [1, 1000000]")


@dataclass(slots=True)
class Choice:
    """The arm played, its probability, and the whole distribution it was drawn from (exact,
    or the Monte-Carlo estimate for ``thompson``); ineligible arms have probability 0."""

    arm: int
    probability: float
    probabilities: FloatArray

    def __post_init__(self) -> None:
        # a plain int whatever picked it: numpy's integers are stored as bytes by sqlite3, and
        # the kernels hand back numpy integers when they run without numba
        object.__setattr__(self, "arm", int(self.arm))


class Scorer(Protocol):
    """What exploration needs of a policy model (``LinUCB`` and ``CalLinUCB`` have both)."""

    def score(self, contexts: FloatArray) -> ArmScores: ...

    def thompson_draws(
        self, contexts: FloatArray, n: int, rng: np.random.Generator
    ) -> FloatArray: ...

    def thompson_transform(
        self, contexts: FloatArray, scores: ArmScores | None = None
    ) -> ThompsonTransform | None: ...


def eligible_mask(n_arms: int, eligible: Sequence[int] | None) -> FloatArray | None:
    """A boolean mask of the eligible arm indices (``None``: every arm)."""
    if eligible is None:
        return None
    mask = np.zeros(n_arms, dtype=bool)
    idx = np.asarray(list(eligible), dtype=np.int64)
    if idx.size == 0:
        raise ModelInputError("at least one arm must be eligible")
    if np.any((idx < 0) | (idx >= n_arms)):
        raise ModelInputError("eligible arm index out of range")
    mask[idx] = True
    return mask


def _masked(values: FloatArray, mask: FloatArray | None) -> FloatArray:
    return values if mask is None else np.where(mask, values, -np.inf)


def _top(ucb: FloatArray) -> tuple[int, float]:
    arm = int(np.argmax(ucb))
    top = float(ucb[arm])
    if not math.isfinite(top):  # NaN is its own argmax; -inf means nothing was scored
        raise ModelInputError(
            "the scores overflow at this context (values too large for the policy's state): "
            "nothing was chosen"
        )
    return arm, top


def _tied(ucb: FloatArray, top: float) -> NDArray[np.bool_]:
    return np.asarray(ucb >= top - TIE_TOLERANCE * (1.0 + abs(top)))


def greedy(ucb: FloatArray, mask: FloatArray | None = None) -> FloatArray:
    """``ucb``'s distribution: the largest eligible bound, ties shared equally."""
    scores = _masked(ucb, mask)
    _, top = _top(scores)
    tied = _tied(scores, top)
    return tied / float(np.count_nonzero(tied))


def uniform(n_arms: int, mask: FloatArray | None = None) -> FloatArray:
    if mask is None:
        return np.full(n_arms, 1.0 / n_arms)
    return mask / float(np.count_nonzero(mask))


def softmax(ucb: FloatArray, temperature: float, mask: FloatArray | None = None) -> FloatArray:
    """``exp(ucb / T)`` normalised over the eligible arms (shifted by the top: no overflow;
    an ineligible arm has probability 0)."""
    _, top = _top(_masked(ucb, mask))
    return softmax_pick(ucb, _eligible(ucb.shape[0], mask), temperature, top, 0.0)[0]


def _eligible(n_arms: int, mask: FloatArray | None) -> NDArray[np.bool_]:
    if mask is not None:
        return np.asarray(mask, dtype=np.bool_)
    every = _EVERY.get(n_arms)
    if every is None:  # read-only and shared: np.ones costs 3 us a decision here
        every = _EVERY[n_arms] = np.ones(n_arms, dtype=np.bool_)
        every.flags.writeable = False
    return every


_EVERY: dict[int, NDArray[np.bool_]] = {}


def thompson_shares(draws: FloatArray, mask: FloatArray | None = None) -> FloatArray:
    """Each arm's share of the argmaxes of ``draws`` (``(n, K)``) over the eligible arms."""
    scores = draws if mask is None else np.where(mask[None, :], draws, -np.inf)
    winners = np.argmax(scores, axis=1)
    return np.bincount(winners, minlength=draws.shape[1]) / float(draws.shape[0])


EXACT_MAX_ARMS = 200  # beyond, O(K^2) quadrature costs more than the Monte-Carlo estimate
IDENTITY_MAPS = Z_GRID[None, :]  # row 0 of a form's draw maps: the identity (never read)


@dataclass(frozen=True, slots=True)
class _Exact:
    """The arrays of one exact Thompson computation (``thompson_exact``, ``thompson_pick``)."""

    c: FloatArray
    s: FloatArray
    eligible: NDArray[np.intp]
    rows: Any
    maps: FloatArray
    nodes: FloatArray
    cdfs: FloatArray


def _exact_inputs(form: ThompsonTransform, mask: FloatArray | None) -> _Exact | None:
    """The exact computation's arrays, or ``None`` where it does not apply: draws that tie
    with positive probability (an eligible arm without spread), non-finite draws, or more
    than ``EXACT_MAX_ARMS`` eligible arms."""
    c, s = np.asarray(form.c, dtype=np.float64), np.asarray(form.s, dtype=np.float64)
    eligible = np.arange(c.shape[0]) if mask is None else np.flatnonzero(mask)
    if (
        eligible.size > EXACT_MAX_ARMS
        or float(s[eligible].min()) <= 0.0
        or not (np.isfinite(c).all() and np.isfinite(s).all())
    ):
        return None
    if form.rows is not None and form.nodes is not None and form.cdfs is not None:
        maps = form.maps if form.maps is not None else IDENTITY_MAPS
        return _Exact(c, s, eligible.astype(np.intp), form.rows, maps, form.nodes, form.cdfs)
    rows = np.zeros(c.shape[0], dtype=np.intp)
    return _Exact(c, s, eligible.astype(np.intp), rows, IDENTITY_MAPS, IDENTITY_NODES, PHI_U)


def thompson_exact(form: ThompsonTransform, mask: FloatArray | None = None) -> FloatArray | None:
    """The exact probability that each eligible arm's draw is the largest: with every draw a
    non-decreasing map of its own standard normal (``c + s T(z)``), ``P(a) = E_z[prod_{b != a}
    P(draw_b < c_a + s_a T_a(z))]``, each factor ``Phi(T_b^-1((y - c_b) / s_b))``, integrated
    over ``z`` by 32-node Gauss-Hermite quadrature. ``None`` when draws tie with positive
    probability (an arm without spread) or there are too many arms: then the Monte-Carlo
    estimate is used."""
    if mask is not None and np.count_nonzero(mask) == 1:
        return np.asarray(mask, dtype=np.float64)
    if mask is None and np.asarray(form.c).shape[0] == 1:
        return np.ones(1)
    inputs = _exact_inputs(form, mask)
    if inputs is None:
        return None
    return _normalised(_wins(inputs))


def _wins(inputs: _Exact) -> FloatArray:
    return wins(
        inputs.c, inputs.s, inputs.eligible, inputs.rows, inputs.nodes, inputs.cdfs,
        float(U_GRID[0]), U_STEP, U_GRID.size, WEIGHTS,
    )  # fmt: skip


def _normalised(wins: FloatArray) -> FloatArray | None:
    total = float(wins.sum())
    if not np.isfinite(total) or total <= 0:
        return None
    return wins / total


def draw_from(form: ThompsonTransform, rng: np.random.Generator) -> FloatArray:
    """One ``(1, K)`` draw ``c + s T(z)``: the same numbers ``thompson_draws(x, 1, rng)``
    gives (one ``standard_normal((1, K))`` from ``rng``), without scoring the arms again."""
    z = rng.standard_normal((1, form.c.shape[0]))
    t = z.copy()
    for table, arms in form.tables:
        idx = np.asarray(arms).ravel()
        t[:, idx] = np.interp(z[:, idx], Z_GRID, table)
    return np.asarray(form.c + form.s * t, dtype=np.float64)


def _thompson_probabilities(
    model: Scorer,
    contexts: FloatArray,
    exploration: Exploration,
    mask: FloatArray | None,
    rng: np.random.Generator,
    played: FloatArray | None = None,
    form: ThompsonTransform | None = None,
) -> FloatArray:
    """Exact where the draws' form allows (``thompson_exact``), else the share of argmaxes
    over ``exploration.draws`` draws (counting the played draw, so it is never 0)."""
    if form is None:
        form = model.thompson_transform(contexts)
    exact = None if form is None else thompson_exact(form, mask)
    if exact is not None:
        return exact
    extra = exploration.draws - (0 if played is None else played.shape[0])
    draws = model.thompson_draws(contexts, max(extra, 1), rng)
    if played is not None:
        draws = np.concatenate([played, draws], axis=0)
    return thompson_shares(draws, mask)


def distribution(
    model: Scorer,
    contexts: FloatArray,
    exploration: Exploration,
    mask: FloatArray | None = None,
    rng: np.random.Generator | None = None,
    scores: ArmScores | None = None,
) -> FloatArray:
    """The probability of every arm at ``contexts`` (``rng`` seeds ``thompson``'s draws)."""
    if exploration.kind == "thompson":
        generator = rng if rng is not None else np.random.default_rng(0)
        return _thompson_probabilities(model, contexts, exploration, mask, generator)
    ucb = (scores if scores is not None else model.score(contexts)).ucb
    if exploration.kind == "softmax":
        return softmax(ucb, exploration.temperature, mask)
    best = greedy(ucb, mask)
    if exploration.kind == "epsilon":
        eps = exploration.epsilon
        return (1.0 - eps) * best + eps * uniform(ucb.shape[0], mask)
    return best


def choose(
    model: Scorer,
    contexts: FloatArray,
    exploration: Exploration,
    rng: Generator,
    mask: FloatArray | None = None,
) -> tuple[Choice, ArmScores]:
    """Score every arm, play one by the exploration rule, and say with what probability.

    ``rng`` is the event's generator (or a function that makes it, called only when the
    decision needs randomness: a ``ucb`` decision without a tie needs none).
    """
    scores = model.score(contexts)
    ucb = _masked(scores.ucb, mask)
    arm, top = _top(ucb)
    kind = exploration.kind
    if kind == "ucb":
        tied = _tied(ucb, top)
        n_tied = int(np.count_nonzero(tied))
        if n_tied > 1:  # the same draw as LinUCB.select, so ucb decisions replay unchanged
            arm = int(_generator(rng).choice(np.flatnonzero(tied)))
        probs = tied / float(n_tied)
        return Choice(arm, float(probs[arm]), probs), scores
    generator = _generator(rng)
    if kind == "thompson":
        return _thompson_choice(model, contexts, exploration, mask, generator, scores), scores
    if kind == "softmax":
        probs, arm = softmax_pick(
            ucb, _eligible(ucb.shape[0], mask), exploration.temperature, top, generator.random()
        )
        return Choice(arm, float(probs[arm]), probs), scores
    probs = distribution(model, contexts, exploration, mask, scores=scores)  # epsilon
    if generator.random() < exploration.epsilon:
        pool = np.flatnonzero(mask) if mask is not None else np.arange(ucb.shape[0])
        arm = int(generator.choice(pool))
    else:
        top_arms = np.flatnonzero(_tied(ucb, top))
        arm = int(generator.choice(top_arms)) if top_arms.size > 1 else arm
    return Choice(arm, float(probs[arm]), probs), scores


def _thompson_choice(
    model: Scorer,
    contexts: FloatArray,
    exploration: Exploration,
    mask: FloatArray | None,
    generator: np.random.Generator,
    scores: ArmScores,
) -> Choice:
    """Play the arm with the largest posterior draw, with its probability: exact where the
    form allows (the draw and the quadrature in one compiled call, ``thompson_pick``), else
    the Monte-Carlo share. A played arm whose exact probability underflows to 0 (a draw beyond
    the quadrature's reach) gets the Monte-Carlo share too, which counts the played draw: a
    logged propensity is never 0."""
    form = model.thompson_transform(contexts, scores)
    exact = False
    if form is None:  # calibrated 0/1 rewards: draws may tie
        played = model.thompson_draws(contexts, 1, generator)
        masked = played if mask is None else np.where(mask[None, :], played, -np.inf)
        arm = int(np.argmax(masked[0])) if np.isfinite(masked.max()) else -1
    else:
        k = form.c.shape[0]
        eligible = np.arange(k) if mask is None else np.flatnonzero(mask)
        if form.rows is not None and form.nodes is not None and form.cdfs is not None:
            rows, nodes, cdfs = form.rows, form.nodes, form.cdfs
            maps = form.maps if form.maps is not None else IDENTITY_MAPS
        else:
            rows, nodes, cdfs, maps = np.zeros(k, np.intp), IDENTITY_NODES, PHI_U, IDENTITY_MAPS
        draws, arm, probs, exact = thompson_pick(
            np.asarray(generator.standard_normal(k)), np.asarray(form.c, np.float64),
            np.asarray(form.s, np.float64), eligible, rows, maps, Z_GRID, nodes, cdfs,
            float(U_GRID[0]), U_STEP, U_GRID.size, WEIGHTS, EXACT_MAX_ARMS,
        )  # fmt: skip
        played = draws[None, :]
    if arm < 0:
        raise ModelInputError("the posterior draws overflow at this context: nothing chosen")
    if not exact or probs[arm] <= 0.0:
        more = model.thompson_draws(contexts, max(exploration.draws - 1, 1), generator)
        probs = thompson_shares(np.concatenate([played, more], axis=0), mask)
    return Choice(arm, float(probs[arm]), probs)


def _generator(rng: Generator) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else rng()


def warm_up() -> None:
    """Compile (or load from numba's cache) the ``softmax`` and ``thompson`` kernels, so that
    the first such decision does not pay for it (the server calls this at start-up)."""
    form = ThompsonTransform(np.array([0.0, 0.1]), np.array([1.0, 1.0]), [])
    thompson_exact(form)
    softmax(np.array([0.0, 0.1]), 1.0)
    rows, eligible = np.zeros(2, dtype=np.intp), np.arange(2)
    thompson_pick(
        np.zeros(2), form.c, form.s, eligible, rows, IDENTITY_MAPS, Z_GRID, IDENTITY_NODES,
        PHI_U, float(U_GRID[0]), U_STEP, U_GRID.size, WEIGHTS, EXACT_MAX_ARMS,
    )  # fmt: skip
