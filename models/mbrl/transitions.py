"""Logged transitions ``(obs, act, next_obs, rew, done)`` with episode ids, and their splits.

The ``.npz`` layout (``caldec mbrl collect`` writes it, ``caldec mbrl replay`` reads it) holds
the arrays ``obs (n, D)``, ``act (n, A)``, ``next_obs (n, D)``, ``rew (n,)``, ``done (n,)`` and,
optionally, ``episode (n,)``. Without ``episode``, a new episode starts wherever ``done`` is set
or ``next_obs[i] != obs[i + 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

IntArray = NDArray[np.int64]

_REQUIRED = ("obs", "act", "next_obs", "rew", "done")


@dataclass(frozen=True)
class Transitions:
    obs: FloatArray
    act: FloatArray
    next_obs: FloatArray
    rew: FloatArray
    done: NDArray[np.bool_]
    episode: IntArray

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise ModelInputError("obs and next_obs must be (n, obs_dim) arrays of one shape")
        if self.act.ndim != 2 or self.act.shape[0] != n:
            raise ModelInputError("act must be (n, act_dim)")
        for name in ("rew", "done", "episode"):
            if getattr(self, name).shape != (n,):
                raise ModelInputError(f"{name} must be (n,)")
        for name in ("obs", "act", "next_obs", "rew"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ModelInputError(f"{name} has non-finite values")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    def take(self, index: IntArray | NDArray[np.bool_]) -> Transitions:
        """The transitions at ``index`` (an index or mask array)."""
        return Transitions(
            self.obs[index],
            self.act[index],
            self.next_obs[index],
            self.rew[index],
            self.done[index],
            self.episode[index],
        )

    def episodes(self) -> list[Transitions]:
        """One ``Transitions`` per episode, in order of first appearance."""
        _, first = np.unique(self.episode, return_index=True)
        return [self.take(np.flatnonzero(self.episode == self.episode[i])) for i in sorted(first)]


def make_transitions(
    obs: FloatArray,
    act: FloatArray,
    next_obs: FloatArray,
    rew: FloatArray,
    done: NDArray[np.bool_],
    episode: IntArray | None = None,
) -> Transitions:
    """Build ``Transitions`` with float64 arrays, inferring episode ids when none are given.

    >>> t = make_transitions(np.zeros((3, 2)), np.zeros((3, 1)), np.ones((3, 2)), np.zeros(3),
    ...                      np.zeros(3, dtype=bool))
    >>> t.episode.tolist()  # next_obs[i] != obs[i + 1]: every step starts a new episode
    [0, 1, 2]
    """
    o = np.asarray(obs, dtype=np.float64)
    a = np.asarray(act, dtype=np.float64)
    if a.ndim == 1:
        a = a.reshape(-1, 1)
    nxt = np.asarray(next_obs, dtype=np.float64)
    d = np.asarray(done, dtype=bool).reshape(-1)
    if episode is None:
        if o.ndim != 2 or nxt.shape != o.shape:
            raise ModelInputError("obs and next_obs must be (n, obs_dim) arrays of one shape")
        starts = np.zeros(o.shape[0], dtype=bool)
        if o.shape[0]:
            starts[0] = True
            starts[1:] = d[:-1] | np.any(nxt[:-1] != o[1:], axis=1)
        episode = np.cumsum(starts) - 1
    return Transitions(
        o,
        a,
        nxt,
        np.asarray(rew, dtype=np.float64).reshape(-1),
        d,
        np.asarray(episode, dtype=np.int64).reshape(-1),
    )


def concatenate(parts: list[Transitions]) -> Transitions:
    """Concatenate in order; episode ids stay as given."""
    if not parts:
        raise ModelInputError("nothing to concatenate")
    return Transitions(
        np.concatenate([p.obs for p in parts]),
        np.concatenate([p.act for p in parts]),
        np.concatenate([p.next_obs for p in parts]),
        np.concatenate([p.rew for p in parts]),
        np.concatenate([p.done for p in parts]),
        np.concatenate([p.episode for p in parts]),
    )


def save_transitions(transitions: Transitions, path: Path) -> None:
    """Write the ``.npz`` layout described in the module docstring."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        arrays = {f.name: getattr(transitions, f.name) for f in fields(transitions)}
        np.savez_compressed(fh, **arrays)


def load_transitions(path: Path) -> Transitions:
    """Read and validate a transitions file; raises ``ModelInputError`` on a bad file."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (OSError, ValueError) as exc:
        raise ModelInputError(f"cannot read transitions file {path}: {exc}") from exc
    missing = [key for key in _REQUIRED if key not in arrays]
    if missing:
        raise ModelInputError(f"{path} lacks {', '.join(missing)}")
    return make_transitions(
        arrays["obs"],
        arrays["act"],
        arrays["next_obs"],
        arrays["rew"],
        arrays["done"],
        arrays.get("episode"),
    )


def random_split(n: int, fraction: float, rng: np.random.Generator) -> tuple[IntArray, IntArray]:
    """Indices ``(train, held_out)`` with ``round(fraction * n)`` held out at random.

    Algorithm 1 as the authors' code runs it: a fresh split of all data every trial.

    >>> train, held = random_split(10, 0.2, np.random.default_rng(0))
    >>> len(train), len(held), sorted(np.concatenate([train, held]).tolist()) == list(range(10))
    (8, 2, True)
    """
    if not 0.0 <= fraction < 1.0:
        raise ModelInputError("fraction must lie in [0, 1)")
    order = rng.permutation(n)
    k = int(round(fraction * n))
    return np.sort(order[k:]), np.sort(order[:k])
