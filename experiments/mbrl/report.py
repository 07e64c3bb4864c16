"""results.json, results.md and plots for PETS runs (CONTRACT: one object per run)."""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from caldec.models.calibration.metrics import thresholds  # noqa: E402

# the agents in table order: the calibrated ones by recalibrator, then the uncalibrated
ARMS = ("calibrated-sigmoid-logit", "calibrated-sigmoid", "calibrated-isotonic", "uncalibrated")


def arm(result: dict[str, Any]) -> str:
    """A run's agent; runs made before agents were named by recalibrator say ``calibrated``."""
    policy = str(result["policy"])
    if policy == "calibrated":
        return f"calibrated-{result.get('params', {}).get('recalibrator', 'isotonic')}"
    return policy


def _arms(variants: dict[str, list[dict[str, Any]]]) -> list[str]:
    return [a for a in ARMS if variants.get(a)] + sorted(set(variants) - set(ARMS))


def _mean_se(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan")
    se = float(arr.std(ddof=1) / np.sqrt(arr.size)) if arr.size > 1 else 0.0
    return float(arr.mean()), se


def _fmt(mean: float, se: float, digits: int = 1) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def _by_task(results: list[dict[str, Any]]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    grouped: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        grouped[r["task"]][arm(r)].append(r)
    return grouped


def _curve(runs: list[dict[str, Any]], key: str) -> tuple[np.ndarray[Any, Any], ...]:
    """Per-trial mean and standard error across runs of a trial-record field."""
    n = min(len(r["trials"]) for r in runs)
    rows = [[r["trials"][t].get(key, float("nan")) for t in range(n)] for r in runs]
    arr = np.asarray(rows, dtype=float)
    with warnings.catch_warnings():  # trial 0 (random) has no model metrics: all-NaN columns
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(arr, axis=0)
        se = (
            np.nanstd(arr, axis=0, ddof=1) / np.sqrt(arr.shape[0]) if arr.shape[0] > 1 else 0 * mean
        )
    return np.arange(n), mean, se


def markdown(results: list[dict[str, Any]]) -> str:
    lines = [
        "# Calibrated PETS: calibrated (by recalibrator) against uncalibrated",
        "",
        "Mean ± standard error over seeds. *Final* is the last trial's return, *mean* the mean",
        "return over the model-based trials (1..T), *cal. error* eq. 2 (20 thresholds, averaged",
        "over state dimensions) of the one-step forecast on each newest episode before it was",
        "trained on, averaged over trials, raw -> recalibrated.",
        "",
        "| task | agent | seeds | trials | env steps | final return | mean return | best return "
        "| cal. error raw -> recal | NLL |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, variants in sorted(_by_task(results).items()):
        for variant in _arms(variants):
            runs = variants[variant]
            m = [r["metrics"] for r in runs]
            final = _mean_se([x["final_return"] for x in m])
            mean = _mean_se([x["mean_return_after_random"] for x in m])
            best = _mean_se([x["best_return"] for x in m])
            raw = _mean_se([x["mean_newest_cal_error_raw"] for x in m])
            rec = _mean_se([x["mean_newest_cal_error_recal"] for x in m])
            nll = _mean_se([x["mean_newest_nll"] for x in m])
            trials = min(len(r["trials"]) for r in runs)
            steps = int(np.mean([x["env_steps"] for x in m]))
            lines.append(
                f"| {task} | {variant} | {len(runs)} | {trials} | {steps} | {_fmt(*final)} "
                f"| {_fmt(*mean)} | {_fmt(*best)} | {_fmt(*raw, 3)} -> {_fmt(*rec, 3)} "
                f"| {_fmt(*nll, 2)} |"
            )
    lines += [
        "",
        "Paired by seed, one agent minus another (mean ± standard error of the per-seed",
        "differences; 'clear' when the mean is more than 2 standard errors from 0):",
        "",
    ]
    for task, variants in sorted(_by_task(results).items()):
        for first, second in _pairs(_arms(variants)):
            lines += _paired(task, first, second, variants)
    lines += ["", "Return per trial (mean over seeds):", ""]
    for task, variants in sorted(_by_task(results).items()):
        for variant in _arms(variants):
            _, mean, _ = _curve(variants[variant], "return")
            lines.append(f"- {task}, {variant}: " + ", ".join(f"{v:.1f}" for v in mean))
    return "\n".join(lines) + "\n"


def _pairs(arms: list[str]) -> list[tuple[str, str]]:
    """Every calibrated agent against the uncalibrated one, then the first calibrated agent
    (the default recalibrator, when it ran) against each other calibrated agent."""
    calibrated = [a for a in arms if a != "uncalibrated"]
    pairs = [(a, "uncalibrated") for a in calibrated if "uncalibrated" in arms]
    return pairs + [(calibrated[0], other) for other in calibrated[1:]]


def _paired(task: str, first: str, second: str, variants: dict[str, Any]) -> list[str]:
    one = {r["seed"]: r["metrics"] for r in variants[first]}
    two = {r["seed"]: r["metrics"] for r in variants[second]}
    seeds = sorted(set(one) & set(two))
    lines = []
    keys = (("mean_return_after_random", "mean return"), ("final_return", "final return"),
            ("mean_newest_cal_error_recal", "held-out cal. error"))  # fmt: skip
    for key, label in keys:
        diff = [one[s][key] - two[s][key] for s in seeds
                if one[s][key] is not None and two[s][key] is not None]  # fmt: skip
        if not diff:
            continue
        m, se = _mean_se(diff)
        verdict = "clear" if len(diff) > 1 and abs(m) > 2 * se else "not clear"
        digits = 3 if key.endswith("recal") else 1
        lines.append(f"- {task}, {first} minus {second}, {label}: {_fmt(m, se, digits)} over "
                     f"{len(diff)} seeds ({verdict})")  # fmt: skip
    return lines


def plot_returns(results: list[dict[str, Any]], path: Path) -> None:
    grouped = _by_task(results)
    fig, axes = plt.subplots(1, len(grouped), figsize=(5 * len(grouped), 3.6), squeeze=False)
    for ax, (task, variants) in zip(axes[0], sorted(grouped.items()), strict=True):
        for variant in _arms(variants):
            runs = variants[variant]
            x, mean, se = _curve(runs, "return")
            ax.plot(x, mean, marker="o", label=f"{variant} (n={len(runs)})")
            ax.fill_between(x, mean - se, mean + se, alpha=0.2)
        ax.set(title=task, xlabel="trial", ylabel="return")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_calibration(results: list[dict[str, Any]], path: Path) -> None:
    grouped = _by_task(results)
    fig, axes = plt.subplots(2, len(grouped), figsize=(5 * len(grouped), 7), squeeze=False)
    for col, (task, variants) in enumerate(sorted(grouped.items())):
        ax = axes[0][col]
        for variant in _arms(variants):
            runs = variants[variant]
            x, raw, _ = _curve(runs, "newest_cal_error_raw")
            _, rec, _ = _curve(runs, "newest_cal_error_recal")
            ax.plot(x[1:], raw[1:], marker="o", label=f"{variant}: raw")
            ax.plot(x[1:], rec[1:], marker="s", linestyle="--", label=f"{variant}: recalibrated")
        ax.set_title(f"{task}\ncalibration error on the newest episode", fontsize=9)
        ax.set(xlabel="trial", ylabel="eq. 2")
        ax.legend(fontsize=7)
        ax = axes[1][col]
        levels = thresholds()
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        for variant in _arms(variants):
            runs = variants[variant]
            last = [r["trials"][-1] for r in runs if "newest_reliability_raw" in r["trials"][-1]]
            if not last:
                continue
            raw = np.mean([t["newest_reliability_raw"] for t in last], axis=0)
            rec = np.mean([t["newest_reliability_recal"] for t in last], axis=0)
            ax.plot(levels, raw, marker="o", label=f"{variant}: raw")
            ax.plot(levels, rec, marker="s", linestyle="--", label=f"{variant}: recalibrated")
        ax.set_title(f"{task}\nreliability on the last trial's episode", fontsize=9)
        ax.set(xlabel="expected", ylabel="observed")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_results(results: list[dict[str, Any]], out: Path, plots: bool = True) -> list[Path]:
    """Write results.json, results.md and (optionally) returns.png and calibration.png."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "results.json", out / "results.md"]
    written[0].write_text(json.dumps(results, indent=1, allow_nan=True))
    written[1].write_text(markdown(results))
    if plots and results:
        plot_returns(results, out / "returns.png")
        plot_calibration(results, out / "calibration.png")
        written += [out / "returns.png", out / "calibration.png"]
    return written
