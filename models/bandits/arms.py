"""A live policy's arm set changes: one more arm, with the prior of a fresh one.

Arms are only ever appended, so every logged ``arm_index`` keeps naming the same arm; a retired
arm stays in the model (its history and its rewards still pending are kept) and is only left
out of the eligible set (``service/bandits/service.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.hybrid import HybridLinUCB
from caldec.models.bandits.linucb import LinUCB
from caldec.models.errors import ModelInputError


def with_new_arm(model: LinUCB, features: ArrayLike | None = None) -> LinUCB:
    """A copy of ``model`` with one more arm (index ``K``) that has learned nothing: ``A = lambda
    I``, ``b = 0``; every other arm's regression and recalibrator is carried over unchanged.
    A hybrid model's new arm needs its ``features`` (its first scores come from the shared part
    over them); a disjoint model takes none."""
    hybrid = isinstance(model, HybridLinUCB)
    if hybrid and features is None:
        raise ModelInputError("a hybrid policy's new arm needs its features")
    if not hybrid and features is not None:
        raise ModelInputError("arm features are for hybrid policies (model 'hybrid')")
    config = dataclasses.replace(model.config, n_arms=model.config.n_arms + 1)
    fresh = type(model)(config)  # its arrays hold the prior, for every arm
    state = model.regression_state()
    prior = fresh.regression_state()
    grown = {
        key: np.concatenate([np.asarray(value), np.asarray(prior[key])[-1:]], axis=0)
        for key, value in state.items()
        if isinstance(value, np.ndarray)
    }
    fresh.load_state({**state, **grown})
    if isinstance(fresh, HybridLinUCB):
        fresh.set_arm_features(config.n_arms - 1, features)  # type: ignore[arg-type]
    if isinstance(model, CalLinUCB) and isinstance(fresh, CalLinUCB):
        fresh.load_recalibrator_state(model.recalibrator_state())
    return fresh
