"""Off-policy estimators of a candidate policy's value from a logged bandit feedback.

A log holds, per round ``i``: the action ``a_i`` the logging policy took, its probability
``p_i = pi_0(a_i | x_i)`` (the propensity), and the reward ``r_i``. A candidate policy gives an
action distribution ``pi(. | x_i)`` per round and a reward model ``q(x_i, .)`` may estimate every
action's expected reward. With ``w_i = pi(a_i | x_i) / p_i`` (Open Bandit Pipeline's
``obp.ope.estimators``, whose formulas these follow):

* direct method:       ``DM    = mean_i sum_a pi(a | x_i) q(x_i, a)``
* inverse propensity:  ``IPS   = mean_i w_i r_i``
* self-normalised IPS: ``SNIPS = sum_i w_i r_i / sum_i w_i``
* doubly robust:       ``DR    = mean_i [sum_a pi(a | x_i) q(x_i, a) + w_i (r_i - q(x_i, a_i))]``

Each estimate is a ratio of sums, ``sum_i u_i / sum_i v_i`` (``v_i = 1`` except SNIPS's
``w_i``), which is what the bootstrap resamples. The effective sample size of the weights is
``(sum w)^2 / sum w^2`` (Kish): about how many on-policy rounds the estimate is worth.

The bootstrap interval [ours, for speed]: rows are dealt at random into at most
``max_blocks`` blocks of equal size (every row its own block below that), and blocks are
resampled with replacement. For independent rounds the block sums are independent, so this is
the ordinary nonparametric bootstrap of the estimate's ratio, at a cost independent of ``n``
once the block sums are taken (1,000,000 rounds: one pass and 2,000-block resamples). The
reward model is held fixed across resamples (as in OBP), so the direct method's interval
ignores the reward model's own error: it is too narrow whenever that model is biased.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

ESTIMATORS: tuple[str, ...] = ("dm", "ips", "snips", "dr")
NEAR_ZERO_PROPENSITY = 1e-3  # below this a propensity makes its weight explode: warn
# [ours] the most of a candidate's probability that may sit where the logger could not act
# (probability 0 in that round) before no estimate of it is trusted
SUPPORT_TOLERANCE = 0.01
DETERMINISTIC = 1.0 - 1e-9  # a logged propensity this high: the logger could act no other way


@dataclass(frozen=True)
class LoggedFeedback:
    """A checked log: ``actions (n,)`` ints in ``[0, K)``, ``rewards (n,)``, ``pscores (n,)``
    in ``(0, 1]``, and the number of actions ``n_actions``."""

    actions: NDArray[np.int64]
    rewards: FloatArray
    pscores: FloatArray
    n_actions: int
    # the logging policy's whole distribution per round, where the log kept it (a row of NaN:
    # not kept); without it, a round logged with probability 1 still shows its support
    logged_dist: FloatArray | None = None

    @classmethod
    def of(
        cls,
        actions: ArrayLike,
        rewards: ArrayLike,
        pscores: ArrayLike,
        n_actions: int,
        logged_dist: ArrayLike | None = None,
    ) -> LoggedFeedback:
        a = np.asarray(actions)
        if a.ndim != 1 or a.size == 0:
            raise ModelInputError("actions must be a non-empty 1-d array")
        if not np.issubdtype(a.dtype, np.integer):
            raise ModelInputError("actions must be integer indices")
        if n_actions < 1 or np.any((a < 0) | (a >= n_actions)):
            raise ModelInputError(f"actions must lie in [0, {n_actions})")
        r = _finite(rewards, "rewards", a.size)
        p = _finite(pscores, "pscores", a.size)
        if np.any((p <= 0.0) | (p > 1.0)):
            raise ModelInputError("pscores (logged propensities) must lie in (0, 1]")
        dist = None
        if logged_dist is not None:
            dist = np.asarray(logged_dist, dtype=np.float64)
            if dist.shape != (a.size, n_actions):
                raise ModelInputError(f"logged_dist must have shape ({a.size}, {n_actions})")
            known = dist[np.isfinite(dist)]
            if np.any((known < 0.0) | (known > 1.0)):
                raise ModelInputError("logged_dist must hold probabilities (or NaN: not kept)")
        return cls(a.astype(np.int64), r, p, int(n_actions), dist)

    def support(self) -> NDArray[np.bool_]:
        """``(n, K)``: whether the logger could have chosen each action in each round, from its
        kept distribution (probability above 0), else from the logged propensity (a round
        logged with probability 1 could have gone no other way; otherwise every action is
        taken as possible). The logged action always could."""
        mask = np.ones((self.n, self.n_actions), dtype=bool)
        certain = self.pscores >= DETERMINISTIC
        mask[certain] = False
        if self.logged_dist is not None:
            kept = np.isfinite(self.logged_dist).all(axis=1)
            mask[kept] = self.logged_dist[kept] > 0.0
        mask[np.arange(self.n), self.actions] = True
        return mask

    @property
    def n(self) -> int:
        return int(self.actions.shape[0])


def _finite(values: ArrayLike, name: str, n: int) -> FloatArray:
    try:
        x = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelInputError(f"{name} must be numeric") from exc
    if x.shape != (n,):
        raise ModelInputError(f"{name} must have shape ({n},), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ModelInputError(f"{name} must contain only finite values")
    return x


def check_distribution(action_dist: ArrayLike, log: LoggedFeedback) -> FloatArray:
    """A candidate's ``(n, K)`` action distribution, checked: finite, non-negative, rows
    summing to 1."""
    pi = np.asarray(action_dist, dtype=np.float64)
    if pi.shape != (log.n, log.n_actions):
        raise ModelInputError(f"action_dist must have shape ({log.n}, {log.n_actions})")
    if not np.all(np.isfinite(pi)) or np.any(pi < 0.0):
        raise ModelInputError("action_dist must be finite and non-negative")
    if not np.allclose(pi.sum(axis=1), 1.0, atol=1e-6):
        raise ModelInputError("every row of action_dist must sum to 1")
    return pi


def round_terms(
    estimator: str,
    log: LoggedFeedback,
    action_dist: FloatArray,
    reward_model: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """Per-round numerator and denominator of ``estimator``: the estimate is
    ``sum(u) / sum(v)``."""
    rows = np.arange(log.n)
    w = action_dist[rows, log.actions] / log.pscores
    ones = np.ones(log.n)
    if estimator == "ips":
        return w * log.rewards, ones
    if estimator == "snips":
        return w * log.rewards, w
    if reward_model is None:
        raise ModelInputError(f"{estimator} needs a reward model")
    q = np.asarray(reward_model, dtype=np.float64)
    if q.shape != action_dist.shape or not np.all(np.isfinite(q)):
        raise ModelInputError("reward_model must be finite with the action_dist's shape")
    direct = np.einsum("ik,ik->i", action_dist, q)
    if estimator == "dm":
        return direct, ones
    if estimator == "dr":
        return direct + w * (log.rewards - q[rows, log.actions]), ones
    raise ModelInputError(f"unknown estimator {estimator!r} (one of {', '.join(ESTIMATORS)})")


@dataclass(frozen=True)
class Estimate:
    """One estimator's value, its bootstrap interval at ``level``, and the weights' effective
    sample size (``n`` for the direct method, whose terms carry no weight)."""

    estimator: str
    value: float
    low: float
    high: float
    level: float
    ess: float
    n: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BootstrapConfig:
    n_resamples: int = 1000
    level: float = 0.95
    max_blocks: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 10 <= self.n_resamples <= 100_000:
            raise ModelInputError("n_resamples must be in [10, 100000]")
        if not 0.5 <= self.level < 1.0:
            raise ModelInputError("level must be in [0.5, 1)")
        if self.max_blocks < 10:
            raise ModelInputError("max_blocks must be at least 10")


def block_sums(
    u: FloatArray, v: FloatArray, max_blocks: int, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """``u`` and ``v`` summed over random blocks (rows themselves when ``n <= max_blocks``)."""
    n = u.shape[0]
    if n <= max_blocks:
        return u, v
    blocks = rng.permutation(n) % max_blocks  # equal sizes, up to one row
    return (
        np.asarray(np.bincount(blocks, weights=u, minlength=max_blocks), dtype=np.float64),
        np.asarray(np.bincount(blocks, weights=v, minlength=max_blocks), dtype=np.float64),
    )


def bootstrap_interval(
    u: FloatArray, v: FloatArray, config: BootstrapConfig
) -> tuple[float, float]:
    """The percentile interval of ``sum(u) / sum(v)`` over resamples of the rows (or blocks)."""
    rng = np.random.default_rng(config.seed)
    bu, bv = block_sums(u, v, config.max_blocks, rng)
    m = bu.shape[0]
    stats = np.empty(config.n_resamples)
    chunk = max(1, 2_000_000 // m)
    for start in range(0, config.n_resamples, chunk):
        size = min(chunk, config.n_resamples - start)
        idx = rng.integers(0, m, size=(size, m))
        num, den = bu[idx].sum(axis=1), bv[idx].sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            stats[start : start + size] = np.where(den != 0, num / den, np.nan)
    stats = stats[np.isfinite(stats)]
    if stats.size == 0:
        return float("nan"), float("nan")
    tail = 50.0 * (1.0 - config.level)
    low, high = np.percentile(stats, [tail, 100.0 - tail])
    return float(low), float(high)


def effective_sample_size(weights: FloatArray) -> float:
    """Kish's ``(sum w)^2 / sum w^2`` (0 when every weight is 0), computed on the weights
    divided by the largest so that huge weights cannot overflow."""
    top = float(np.max(np.abs(weights))) if weights.size else 0.0
    if not np.isfinite(top) or top == 0.0:
        return 0.0 if top == 0.0 else 1.0
    w = weights / top
    return float(w.sum() ** 2 / float(w @ w))


def estimate(
    estimator: str,
    log: LoggedFeedback,
    action_dist: ArrayLike,
    reward_model: ArrayLike | None = None,
    bootstrap: BootstrapConfig | None = None,
) -> Estimate:
    """``estimator``'s value of the candidate ``action_dist`` on ``log``, with its interval."""
    config = bootstrap or BootstrapConfig()
    pi = check_distribution(action_dist, log)
    q = None if reward_model is None else np.asarray(reward_model, dtype=np.float64)
    u, v = round_terms(estimator, log, pi, q)
    total = float(v.sum())
    with np.errstate(over="ignore", invalid="ignore"):
        value = float(u.sum() / total) if total != 0 else float("nan")
    # no interval around a value that is not finite (a propensity near 0 overflowed a weight)
    low, high = bootstrap_interval(u, v, config) if np.isfinite(value) else (np.nan, np.nan)
    w = pi[np.arange(log.n), log.actions] / log.pscores
    ess = float(log.n) if estimator == "dm" else effective_sample_size(w)
    return Estimate(estimator, value, low, high, config.level, ess, log.n)


@dataclass
class Diagnostics:
    """What makes an estimate untrustworthy, in words a user can act on."""

    warnings: list[str] = field(default_factory=list)
    min_pscore: float = 1.0
    near_zero_pscores: int = 0
    untried_mass: float = 0.0  # the candidate's mean probability on actions the log never took
    max_weight: float = 0.0
    # the candidate's mean probability, per round, on actions the logger could not choose in
    # that round; and the share of rounds the logger could act only one way
    unsupported_mass: float = 0.0
    deterministic_share: float = 0.0
    trusted: bool = True  # False: no estimate of this candidate can be relied on


def diagnose(log: LoggedFeedback, action_dist: FloatArray) -> Diagnostics:
    out = Diagnostics(min_pscore=float(log.pscores.min()))
    out.near_zero_pscores = int(np.count_nonzero(log.pscores < NEAR_ZERO_PROPENSITY))
    if out.near_zero_pscores:
        out.warnings.append(
            f"{out.near_zero_pscores} logged propensities are below {NEAR_ZERO_PROPENSITY:g} "
            f"(smallest {out.min_pscore:.3g}): their importance weights dominate IPS and DR"
        )
    tried = np.bincount(log.actions, minlength=log.n_actions) > 0
    out.untried_mass = float(action_dist[:, ~tried].sum(axis=1).mean()) if (~tried).any() else 0.0
    if out.untried_mass > 0:
        out.warnings.append(
            f"the candidate puts {out.untried_mass:.1%} of its probability on "
            f"{int((~tried).sum())} actions the log never took: IPS and SNIPS cannot see their "
            "rewards (they count as 0), DR and DM rely on the reward model there"
        )
    w = action_dist[np.arange(log.n), log.actions] / log.pscores
    out.max_weight = float(w.max())
    out.deterministic_share = float(np.mean(log.pscores >= DETERMINISTIC))
    out.unsupported_mass = float(np.where(log.support(), 0.0, action_dist).sum(axis=1).mean())
    if out.unsupported_mass > SUPPORT_TOLERANCE:
        out.trusted = False
        out.warnings.append(
            f"not trusted: the candidate puts {out.unsupported_mass:.1%} of its probability on "
            "unsupported actions, ones the logger could not choose in those rounds (probability "
            f"0 there; {out.deterministic_share:.0%} of the rounds were logged deterministically, "
            "with probability 1). No estimator sees those rewards: IPS counts them as 0, SNIPS "
            "reweights the rest, DM and DR extrapolate the reward model. Log with exploration "
            "(epsilon, softmax or thompson) to evaluate other policies"
        )
    return out


def evaluate_candidate(
    log: LoggedFeedback,
    action_dist: ArrayLike,
    reward_model: ArrayLike | None,
    estimators: tuple[str, ...] = ESTIMATORS,
    bootstrap: BootstrapConfig | None = None,
) -> dict[str, Any]:
    """Every estimator's ``Estimate`` (as dicts) and the ``Diagnostics`` of one candidate."""
    unknown = sorted(set(estimators) - set(ESTIMATORS))
    if unknown:
        raise ModelInputError(f"unknown estimator(s) {unknown} (one of {', '.join(ESTIMATORS)})")
    pi = check_distribution(action_dist, log)
    diagnostics = diagnose(log, pi)
    out = {
        name: {
            **estimate(name, log, pi, reward_model, bootstrap).as_dict(),
            "trusted": diagnostics.trusted,
        }
        for name in estimators
    }
    return {"estimates": out, "diagnostics": asdict(diagnostics)}
