"""Plots of the bandit benchmark (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import norm  # noqa: E402

from caldec.experiments.bandits.policies import (  # noqa: E402
    BEST_LINUCB,
    REFERENCE_CALLINUCB,
    REFERENCE_LINUCB,
)
from caldec.models.calibration.metrics import reliability_curve  # noqa: E402

CURVE_POLICIES = (
    REFERENCE_LINUCB,
    BEST_LINUCB,
    "linucb-noise-a1",
    REFERENCE_CALLINUCB,
    "callinucb-holdout",
    "callinucb-auto-platt",
    "mabwiser-linucb",
    "vw-squarecb",
    "random",
)
CALIBRATED = REFERENCE_CALLINUCB
Z90 = float(norm.ppf(0.95))


def _grid(n: int) -> tuple[Any, list[Any]]:
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


def _save(fig: Any, legend_axes: Any, path: Path) -> str:
    """Writes the figure (its legend on ``legend_axes``) and returns the file's name."""
    legend_axes.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def regret_curves(results: list[dict[str, Any]], out: Path) -> str:
    datasets = list(dict.fromkeys(r["dataset"] for r in results))
    fig, axes = _grid(len(datasets))
    for ax, dataset in zip(axes, datasets, strict=True):
        for policy in CURVE_POLICIES:
            curves = [
                r["regret_curve"]
                for r in results
                if r["dataset"] == dataset and r["policy"] == policy
            ]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            mean = np.mean([c[:n] for c in curves], axis=0)
            horizon = next(r["metrics"]["rounds"] for r in results if r["dataset"] == dataset)
            ax.plot(
                np.linspace(0, horizon, n),
                mean,
                label=policy,
                linestyle="--" if policy in (BEST_LINUCB, "linucb-noise-a1") else "-",
            )
        ax.set_title(dataset)
        ax.set_xlabel("round")
        ax.set_ylabel("cumulative regret")
    return _save(fig, axes[0], out / "regret_curves.png")


def reliability(figure_traces: dict[str, dict[str, Any]], out: Path) -> str | None:
    datasets = [d for d, runs in figure_traces.items() if CALIBRATED in runs]
    if not datasets:
        return None
    fig, axes = _grid(len(datasets))
    for ax, dataset in zip(axes, datasets, strict=True):
        task, trace = figure_traces[dataset][CALIBRATED]
        half = slice(task.n_rounds // 2, None)
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        for pit, label in ((trace.pit_raw, "raw"), (trace.pit_recal, "recalibrated")):
            levels, observed = reliability_curve(pit[half])
            ax.plot(levels, observed, marker="o", markersize=3, label=label)
        kind = "randomised PIT, Bernoulli" if trace.reward_type == "binary" else "Gaussian"
        ax.set_title(f"{dataset}: {CALIBRATED}, seed 0 ({kind})", fontsize=9)
        ax.set_xlabel("expected quantile p")
        ax.set_ylabel("observed frequency")
    return _save(fig, axes[0], out / "reliability.png")


def effective_z(figure_traces: dict[str, dict[str, Any]], out: Path) -> str | None:
    """Each refit's effective z per arm (seed 0): the shared recalibrator of ``callinucb-a1``
    (one line) and the per-arm ones of ``callinucb-arm`` (one line per arm)."""
    datasets = [d for d, runs in figure_traces.items() if CALIBRATED in runs]
    if not datasets:
        return None
    fig, axes = _grid(len(datasets))
    for ax, dataset in zip(axes, datasets, strict=True):
        runs = figure_traces[dataset]
        for policy, style in ((CALIBRATED, "-"), ("callinucb-arm", ":")):
            if policy not in runs or not runs[policy][1].z_trace:
                continue
            trace = runs[policy][1]
            rounds = [t for t, _ in trace.z_trace]
            z = np.array([zs for _, zs in trace.z_trace])
            if policy == CALIBRATED:
                ax.plot(rounds, z[:, 0], style, color="black", label=f"{policy} (all arms)")
            else:
                for arm in range(z.shape[1]):
                    ax.plot(rounds, z[:, arm], style, linewidth=0.8)
                ax.plot([], [], style, color="grey", label=f"{policy} (one line per arm)")
        ax.axhline(1.0, color="grey", linewidth=0.6)
        ax.set_title(dataset)
        ax.set_xlabel("round of the refit")
        ax.set_ylabel("effective z (alpha = 1)")
        ax.set_yscale("log")
    return _save(fig, axes[0], out / "effective_z.png")


def figure4(figure_traces: dict[str, dict[str, Any]], out: Path, cases: int = 25) -> str | None:
    """Appendix Figure 4: at rounds where CalLinUCB picked the optimal arm and LinUCB did not,
    each algorithm's estimate of the expected reward with its 90% interval, for the optimal arm
    and for the arm LinUCB chose, beside the rewards those arms paid. LinUCB's estimate is the
    regression's mean with ``mean +- 1.645 s``; CalLinUCB's is the recalibrated expected reward
    with the recalibrated width, ``expected +- 1.645 (z_eff / alpha) s``."""
    candidates = []
    for dataset, runs in figure_traces.items():
        if CALIBRATED not in runs or REFERENCE_LINUCB not in runs or dataset == "synthetic":
            continue
        task, cal = runs[CALIBRATED]
        lin = runs[REFERENCE_LINUCB][1]
        optimal = task.optimal_arms
        rounds = [
            t
            for t in range(task.n_rounds // 2, task.n_rounds)
            if cal.chosen[t] == optimal[t] and lin.chosen[t] != optimal[t]
        ]
        candidates.append((len(rounds), dataset, rounds[:cases]))
    if not candidates or max(candidates)[0] < 3:
        return None
    _, dataset, rounds = max(candidates)  # the dataset with the most such rounds
    task, cal = figure_traces[dataset][CALIBRATED]
    lin = figure_traces[dataset][REFERENCE_LINUCB][1]
    optimal = task.optimal_arms
    alpha = 1.0
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, (title, trace) in zip(
        axes, (("LinUCB (alpha 1)", lin), (f"{CALIBRATED} (recalibrated)", cal)), strict=True
    ):
        for offset, (arms, color, label) in enumerate(
            (
                (optimal[rounds], "tab:green", "optimal arm"),
                (lin.chosen[rounds], "tab:red", "arm LinUCB chose"),
            )
        ):
            centre = trace.scores_expected[rounds, arms]
            width = Z90 * trace.scores_std[rounds, arms] * trace.scores_z[rounds, arms] / alpha
            x = np.arange(len(rounds)) + 0.2 * offset
            ax.errorbar(
                x, centre, yerr=width, fmt="o", color=color, capsize=2,
                label=f"{label}: expected reward, 90% interval",
            )  # fmt: skip
            ax.scatter(
                x,
                task.rewards[rounds, arms],
                marker="x",
                color=color,
                label=f"{label}: observed reward",
            )
        ax.set_title(f"{dataset}: {title}")
        ax.set_xlabel("case (round where only CalLinUCB chose the optimal arm)")
    axes[0].set_ylabel("reward")
    return _save(fig, axes[0], out / "figure4.png")


def write_all(
    results: list[dict[str, Any]], figure_traces: dict[str, dict[str, Any]], out: Path
) -> list[str]:
    written = [regret_curves(results, out)]
    made_plots = (
        reliability(figure_traces, out),
        effective_z(figure_traces, out),
        figure4(figure_traces, out),
    )
    for made in made_plots:
        if made is not None:
            written.append(made)
    return written
