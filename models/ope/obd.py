"""The Open Bandit Dataset's CSV files (Saito et al., 2021; ZOZOTOWN, CC BY 4.0) as a
``BanditLog``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import BanditLog


def read_obd(path: Path) -> BanditLog:
    """An Open Bandit Dataset CSV (``item_id, position, click, propensity_score``,
    ``user_feature_*`` hashed categories, ``user-item_affinity_*``): the context is the
    one-hot user features, the affinities and the one-hot position (1-3 become 0-2)."""
    import pandas as pd

    frame = pd.read_csv(path)
    need = {"item_id", "position", "click", "propensity_score"}
    if not need <= set(frame.columns):
        raise ModelInputError(f"{path.name}: an OBD file needs {', '.join(sorted(need))}")
    user = [c for c in frame.columns if c.startswith("user_feature_")]
    affinity = [c for c in frame.columns if c.startswith("user-item_affinity_")]
    onehot = pd.get_dummies(frame[user].astype(str), dtype=float)
    position = frame["position"].to_numpy(dtype=np.int64) - int(frame["position"].min())
    slots = pd.get_dummies(position, prefix="position", dtype=float)
    parts = [onehot, frame[affinity].astype(float), slots]
    features = pd.concat(parts, axis=1)
    n_actions = int(frame["item_id"].max()) + 1
    index = frame.get("Unnamed: 0", frame.index)
    return BanditLog(
        contexts=features.to_numpy(dtype=np.float64),
        actions=frame["item_id"].to_numpy(dtype=np.int64),
        rewards=frame["click"].to_numpy(dtype=np.float64),
        pscores=frame["propensity_score"].to_numpy(dtype=np.float64),
        n_actions=n_actions,
        event_ids=[f"{path.name.split('.')[0]}:{i}" for i in index],
        positions=position,
        feature_names=list(features.columns),
    ).check()
