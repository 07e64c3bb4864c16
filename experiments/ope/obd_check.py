"""docs/ope's Open Bandit Dataset check (real logs from ZOZOTOWN, CC BY 4.0; Saito et al.,
2021): two logs of the same week, one by a uniform-random policy, one by Bernoulli Thompson
sampling (BTS), 10,000 rounds each in the sample that ships with obp 0.4.1.

1. **Uniform from the BTS log.** Estimate the uniform-random policy's click rate with DM, IPS,
   SNIPS and DR from the BTS log (every item has probability 1/80 at each position), and
   compare with the random log's own mean click rate (its on-policy value, with a bootstrap
   interval). This is the check OBP's paper runs on the full data.
2. **BTS from the random log** (the other way round, where the data allow). BTS's probability
   of each item at each position is only logged for the items it showed, and it changed during
   the week (the posterior was updated in batches): we approximate BTS's distribution at a
   random-log round by, for every (item, position), the propensity BTS logged for it nearest in
   time, renormalised per position; an item BTS never showed at a position gets 0. The truth is
   the BTS log's own mean click rate.

The reward model of DM and DR is a cross-fitted ridge regression per item on the one-hot user
features, the user-item affinities and the position (``models.ope.reward_model``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from caldec import __version__
from caldec.experiments.ope import obd_hybrid
from caldec.models.ope.estimators import BootstrapConfig, bootstrap_interval, evaluate_candidate
from caldec.models.ope.logs import BanditLog
from caldec.models.ope.obd import read_obd
from caldec.models.ope.reward_model import cross_fitted_rewards

FILES = ("random_all.csv.gz", "bts_all.csv.gz")
ESTIMATORS = ("dm", "ips", "snips", "dr")


def find_obd(dirs: list[Path]) -> Path | None:
    for base in dirs:
        for folder in (base / "obd", base):
            if all((folder / f).is_file() for f in FILES):
                return folder
    return None


def _mean_with_interval(rewards: np.ndarray, config: BootstrapConfig) -> dict[str, float]:
    low, high = bootstrap_interval(rewards, np.ones_like(rewards), config)
    return {"value": float(rewards.mean()), "low": low, "high": high, "n": int(rewards.size)}


def bts_distribution(bts_csv: Path, target_csv: Path, n_actions: int) -> np.ndarray:
    """BTS's ``(n, K)`` distribution at each round of ``target_csv`` (module docstring, 2)."""
    bts = pd.read_csv(bts_csv, usecols=["timestamp", "item_id", "position", "propensity_score"])
    target = pd.read_csv(target_csv, usecols=["timestamp", "position"])
    t_bts = pd.to_datetime(bts["timestamp"]).astype("int64").to_numpy()
    t_target = pd.to_datetime(target["timestamp"]).astype("int64").to_numpy()
    positions = target["position"].to_numpy()
    dist = np.zeros((len(target), n_actions))
    for (item, pos), group in bts.groupby(["item_id", "position"]):
        rows = np.flatnonzero(positions == pos)
        times = t_bts[group.index.to_numpy()]
        order = np.argsort(times)
        times, scores = times[order], group["propensity_score"].to_numpy()[order]
        right = np.clip(np.searchsorted(times, t_target[rows]), 0, len(times) - 1)
        left = np.clip(right - 1, 0, len(times) - 1)
        nearer = np.abs(times[left] - t_target[rows]) <= np.abs(times[right] - t_target[rows])
        dist[rows, int(item)] = np.where(nearer, scores[left], scores[right])
    return dist / dist.sum(axis=1, keepdims=True)


def _estimates(log: BanditLog, dist: np.ndarray, config: BootstrapConfig) -> dict[str, Any]:
    q = cross_fitted_rewards(
        log.contexts, log.actions, log.rewards, log.n_actions, rng=np.random.default_rng(0)
    )
    return evaluate_candidate(log.feedback(), dist, q, ESTIMATORS, config)


def run_obd_check(
    folder: Path, resamples: int = 1000, seed: int = 0, hybrid: bool = True
) -> dict[str, Any]:
    """Both checks of the module docstring, and (``hybrid``, when the item table is there)
    hybrid against disjoint candidates on the random log (``experiments.ope.obd_hybrid``)."""
    config = BootstrapConfig(n_resamples=resamples, seed=seed)
    random_csv, bts_csv = folder / FILES[0], folder / FILES[1]
    random_log, bts_log = read_obd(random_csv), read_obd(bts_csv)
    k = max(random_log.n_actions, bts_log.n_actions)
    uniform = np.full((bts_log.n, k), 1.0 / k)
    first = _estimates(bts_log, uniform, config)
    bts_dist = bts_distribution(bts_csv, random_csv, k)
    second = _estimates(random_log, bts_dist, config)
    extra: dict[str, Any] = {}
    if hybrid and (folder / obd_hybrid.ITEMS_FILE).is_file():
        extra["hybrid"] = obd_hybrid.run_hybrid_check(folder, random_log, bts_log, config)
    return {
        "data": str(folder),
        "rounds": {"random": random_log.n, "bts": bts_log.n},
        "n_actions": k,
        "positions": 3,
        "uniform_from_bts": {
            "truth": _mean_with_interval(random_log.rewards, config),
            **first,
        },
        "bts_from_random": {
            "truth": _mean_with_interval(bts_log.rewards, config),
            **second,
        },
        **extra,
        "resamples": resamples,
        "seed": seed,
        "version": __version__,
    }


def markdown(result: dict[str, Any]) -> str:
    names = {"dm": "DM", "ips": "IPS", "snips": "SNIPS", "dr": "DR"}
    lines = [
        "# Off-policy evaluation on the Open Bandit Dataset",
        "",
        f"{result['rounds']['random']} rounds logged by a uniform-random policy and "
        f"{result['rounds']['bts']} by Bernoulli Thompson sampling, {result['n_actions']} items, "
        "3 positions, click rewards (ZOZOTOWN, CC BY 4.0). Intervals: 95% bootstrap.",
        "",
    ]
    for key, title in (
        ("uniform_from_bts", "The uniform-random policy, estimated from the BTS log"),
        ("bts_from_random", "Bernoulli TS, estimated from the random log"),
    ):
        part = result[key]
        truth = part["truth"]
        lines += [
            f"## {title}",
            "",
            f"Truth (the other log's own mean click rate): {truth['value']:.5f} "
            f"[{truth['low']:.5f}, {truth['high']:.5f}].",
            "",
            "| estimator | value | 95% interval | relative error | covers the truth | ESS |",
            "|---|---:|---|---:|---|---:|",
        ]
        for name, est in part["estimates"].items():
            rel = (est["value"] - truth["value"]) / truth["value"]
            covers = "yes" if est["low"] <= truth["value"] <= est["high"] else "no"
            lines.append(
                f"| {names[name]} | {est['value']:.5f} | [{est['low']:.5f}, {est['high']:.5f}] "
                f"| {rel:+.1%} | {covers} | {est['ess']:.0f} |"
            )
        lines += ["", *(f"- warning: {w}" for w in part["diagnostics"]["warnings"]), ""]
    if "hybrid" in result:
        lines += obd_hybrid.markdown(result["hybrid"])
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, key, title in zip(
        axes,
        ("uniform_from_bts", "bts_from_random"),
        ("uniform, from the BTS log", "BTS, from the random log"),
        strict=True,
    ):
        part = result[key]
        truth = part["truth"]
        ax.axvspan(truth["low"], truth["high"], color="grey", alpha=0.25, label="truth (95%)")
        ax.axvline(truth["value"], color="black")
        for i, est in enumerate(part["estimates"].values()):
            err = [[est["value"] - est["low"]], [est["high"] - est["value"]]]
            ax.errorbar(est["value"], i, xerr=err, fmt="o", capsize=3)
        ax.set_yticks(range(4), [n.upper() for n in part["estimates"]])
        ax.invert_yaxis()
        ax.set_xlabel("click rate")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(result: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "results.md").write_text(markdown(result))
    plot(result, out / "obd.png")
    if "hybrid" in result:
        obd_hybrid.plot(result["hybrid"], out / "obd_hybrid.png")
