"""Contextual-bandit tasks made from labelled tables and from a synthetic linear model.

Protocol (docs/paper-notes.md, section 3, following Riquelme et al., 2018) [ours]: one arm per
class, reward 1 when the arm is the true class and 0 otherwise; contexts standardised; rows in a
seeded random order, the first ``horizon`` of them played; a constant 1 is prepended to every
context as an intercept column (the regressions have no separate bias term). Mushroom has two
arms, eat and skip: skipping gives 0, eating an edible mushroom +5, eating a poisonous one
-35 or +5 with probability 1/2 each.
Every task carries the realised reward of every arm and its expectation, so the oracle (argmax of
the expectation) and the regret against it are exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from caldec.models.datasets.bandit_tables import LabelledTable, load_table
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

SYNTHETIC = "synthetic"


@dataclass(frozen=True)
class BanditTask:
    """``rewards[t, a]`` is what arm ``a`` pays at round ``t``; ``expected[t, a]`` its mean."""

    name: str
    contexts: FloatArray
    rewards: FloatArray
    expected: FloatArray
    arms: list[str]

    def __post_init__(self) -> None:
        n, k = self.rewards.shape
        if self.contexts.shape[0] != n or self.expected.shape != (n, k) or len(self.arms) != k:
            raise ModelInputError("contexts, rewards, expected and arms do not agree in shape")

    @property
    def n_rounds(self) -> int:
        return int(self.contexts.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.contexts.shape[1])

    @property
    def optimal_arms(self) -> NDArray[np.int64]:
        return np.asarray(np.argmax(self.expected, axis=1), dtype=np.int64)

    def head(self, horizon: int | None) -> BanditTask:
        if horizon is None or horizon >= self.n_rounds:
            return self
        return BanditTask(
            self.name,
            self.contexts[:horizon],
            self.rewards[:horizon],
            self.expected[:horizon],
            self.arms,
        )


def with_intercept(x: FloatArray) -> FloatArray:
    """``[1, x]`` for every row.

    >>> with_intercept(np.zeros((1, 2))).tolist()
    [[1.0, 0.0, 0.0]]
    """
    return np.column_stack([np.ones(x.shape[0]), x])


def classification_task(table: LabelledTable, rng: np.random.Generator) -> BanditTask:
    """One arm per class (sorted class names), reward 1 for the true class; rows shuffled."""
    classes = sorted(set(table.labels.tolist()))
    if len(classes) < 2:
        raise ModelInputError(f"{table.name} has fewer than 2 classes")
    order = rng.permutation(table.labels.size)
    index = {c: i for i, c in enumerate(classes)}
    label_idx = np.array([index[c] for c in table.labels[order]], dtype=np.int64)
    rewards = np.zeros((order.size, len(classes)))
    rewards[np.arange(order.size), label_idx] = 1.0
    return BanditTask(table.name, with_intercept(table.x[order]), rewards, rewards.copy(), classes)


def mushroom_task(table: LabelledTable, rng: np.random.Generator) -> BanditTask:
    """Arms (eat, skip); the poisonous label is ``p`` (UCI) or ``poisonous``."""
    order = rng.permutation(table.labels.size)
    poisonous = np.isin(table.labels[order], ["p", "poisonous"])
    lucky = rng.uniform(size=order.size) < 0.5
    eat = np.where(poisonous, np.where(lucky, 5.0, -35.0), 5.0)
    eat_mean = np.where(poisonous, -15.0, 5.0)
    zeros = np.zeros(order.size)
    return BanditTask(
        table.name,
        with_intercept(table.x[order]),
        np.column_stack([eat, zeros]),
        np.column_stack([eat_mean, zeros]),
        ["eat", "skip"],
    )


def synthetic_linear_task(
    rng: np.random.Generator,
    n_rounds: int = 5000,
    n_features: int = 10,
    n_arms: int = 5,
    noise: float = 0.5,
) -> BanditTask:
    """``r_a = x . theta_a + noise * eps``, ``x ~ N(0, I)``, ``theta_a ~ N(0, I / d)``: the linear
    model LinUCB assumes holds exactly, and the optimal arm is ``argmax_a x . theta_a``."""
    x = rng.normal(size=(n_rounds, n_features))
    theta = rng.normal(size=(n_arms, n_features)) / np.sqrt(n_features)
    expected = x @ theta.T
    rewards = expected + noise * rng.normal(size=expected.shape)
    return BanditTask(SYNTHETIC, x, rewards, expected, [f"arm{i}" for i in range(n_arms)])


def task_from_table(table: LabelledTable, seed: int, horizon: int | None = None) -> BanditTask:
    """The bandit task of an encoded table in seed ``seed``'s row order."""
    rng = np.random.default_rng(seed)
    make = mushroom_task if table.name == "mushroom" else classification_task
    return make(table, rng).head(horizon)


def load_task(
    name_or_path: str,
    seed: int,
    search_dirs: Sequence[Path] = (),
    horizon: int | None = None,
    label: str | None = None,
) -> BanditTask:
    """The bandit task for a dataset name or a CSV/parquet path, in seed ``seed``'s row order."""
    if name_or_path == SYNTHETIC:
        return synthetic_linear_task(np.random.default_rng(seed), n_rounds=horizon or 5000)
    return task_from_table(load_table(name_or_path, search_dirs, label), seed, horizon)
