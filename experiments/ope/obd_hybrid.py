"""docs/ope's hybrid check on the Open Bandit Dataset: arms described by their item features
against one regression per arm, valued off-policy on the uniform-random log.

Each candidate is played along the random log (10,000 rounds, 80 items, 3 positions; it learns
every logged click as it goes, as ``caldec ope`` does) and valued by DM, IPS, SNIPS and DR from
that log, whose propensities are known exactly (1/80). The yardsticks are the logged policies'
own on-policy values: the random log's mean click rate and the Bernoulli-TS log's.

The candidates' context is the one-hot user features and the one-hot position (27 numbers;
the 80 user-item affinities are left out so that the hybrid's shared part, context x item
features, stays 243 numbers). Each item is described by its ``item_feature_0`` (a number,
standardised), the one-hot ``item_feature_3`` (7 categories) and a constant 1
(``random_item_context.csv``): 9 features. [ours: the item table's two larger categorical
columns, 12 and 21 categories, are left out for the same reason.] The reward model of DM and DR
is the one of docs/ope's main check (every context column).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from caldec.models.bandits.offline import candidate_distribution
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.ope.estimators import BootstrapConfig, evaluate_candidate
from caldec.models.ope.logs import BanditLog
from caldec.models.ope.reward_model import cross_fitted_rewards

ESTIMATORS = ("dm", "ips", "snips", "dr")
ITEMS_FILE = "random_item_context.csv"
CANDIDATES: dict[str, dict[str, Any]] = {
    "LinUCB, disjoint": {"algorithm": "linucb"},
    "LinUCB, hybrid": {"algorithm": "linucb", "model": "hybrid"},
    "CalLinUCB, disjoint": {"algorithm": "callinucb", "refit_mode": "inline"},
    "CalLinUCB, hybrid": {"algorithm": "callinucb", "refit_mode": "inline", "model": "hybrid"},
}


def item_features(path: Path, n_items: int) -> np.ndarray:
    """``(n_items, 9)``: each item's standardised ``item_feature_0``, its one-hot
    ``item_feature_3`` and a 1, in item-id order."""
    items = pd.read_csv(path).set_index("item_id").reindex(range(n_items))
    if items["item_feature_0"].isna().any():
        raise ValueError(f"{path} does not describe every item 0..{n_items - 1}")
    numeric = items["item_feature_0"].to_numpy(dtype=np.float64)
    numeric = (numeric - numeric.mean()) / (numeric.std() or 1.0)
    category = pd.get_dummies(items["item_feature_3"].astype(str)).to_numpy(dtype=np.float64)
    return np.column_stack([numeric, category, np.ones(n_items)])


def small_context(log: BanditLog) -> BanditLog:
    """The log with the user-item affinities left out of its contexts."""
    names = log.feature_names or []
    keep = [i for i, name in enumerate(names) if not name.startswith("user-item_affinity_")]
    return dataclasses.replace(
        log, contexts=log.contexts[:, keep], feature_names=[names[i] for i in keep]
    )


def run_hybrid_check(
    folder: Path, random_log: BanditLog, bts_log: BanditLog, config: BootstrapConfig
) -> dict[str, Any]:
    """Every candidate's estimates on the random log, and the logged policies' values."""
    log = small_context(random_log)
    features = item_features(folder / ITEMS_FILE, log.n_actions)
    q = cross_fitted_rewards(
        random_log.contexts, random_log.actions, random_log.rewards, random_log.n_actions,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    candidates = {}
    for name, params in CANDIDATES.items():
        described = {"arm_features": features.tolist()} if params.get("model") == "hybrid" else {}
        policy = PolicyConfig(**params, **described)
        dist = candidate_distribution(policy, log)
        candidates[name] = evaluate_candidate(log.feedback(), dist, q, ESTIMATORS, config)
    return {
        "context_features": int(log.contexts.shape[1]),
        "arm_features": int(features.shape[1]),
        "logged": {
            "uniform (the random log)": float(random_log.rewards.mean()),
            "Bernoulli TS (the BTS log)": float(bts_log.rewards.mean()),
        },
        "clicks": int(random_log.rewards.sum()),
        "candidates": candidates,
    }


def markdown(part: dict[str, Any]) -> list[str]:
    logged = part["logged"]
    lines = [
        "## Hybrid against disjoint, valued on the random log",
        "",
        f"Each candidate is played along the random log (learning its {part['clicks']} clicks "
        f"as it goes), on {part['context_features']} context numbers (one-hot user features "
        f"and position); the hybrid ones describe each item by {part['arm_features']} numbers "
        "(experiments/ope/obd_hybrid.py). The logged policies' own values: "
        + ", ".join(f"{name} {value:.5f}" for name, value in logged.items())
        + ".",
        "",
        "| candidate | DM | IPS | SNIPS [95%] | DR [95%] | ESS |",
        "|---|---:|---:|---|---|---:|",
    ]
    for name, result in part["candidates"].items():
        est = result["estimates"]
        snips, dr = est["snips"], est["dr"]
        lines.append(
            f"| {name} | {est['dm']['value']:.5f} | {est['ips']['value']:.5f} | "
            f"{snips['value']:.5f} [{snips['low']:.5f}, {snips['high']:.5f}] | "
            f"{dr['value']:.5f} [{dr['low']:.5f}, {dr['high']:.5f}] | {snips['ess']:.0f} |"
        )
    return [*lines, ""]


def plot(part: dict[str, Any], path: Path) -> None:
    """SNIPS and DR with their intervals per candidate, beside the logged policies' values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.2))
    names = list(part["candidates"])
    for offset, (estimator, colour) in enumerate((("snips", "C0"), ("dr", "C1"))):
        for i, name in enumerate(names):
            est = part["candidates"][name]["estimates"][estimator]
            err = [[est["value"] - est["low"]], [est["high"] - est["value"]]]
            label = estimator.upper() if i == 0 else None
            ax.errorbar(est["value"], i + 0.15 * offset, xerr=err, fmt="o", capsize=3,
                        color=colour, label=label)  # fmt: skip
    for (name, value), style in zip(part["logged"].items(), ("--", ":"), strict=False):
        ax.axvline(value, color="black", linestyle=style, label=f"logged: {name}")
    ax.set_yticks(range(len(names)), names)
    ax.invert_yaxis()
    ax.set_xlabel("click rate (estimated on the random log)")
    ax.set_title("Hybrid against disjoint candidates, OBD random log")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
