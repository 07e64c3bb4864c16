"""``caldec inventory compare``: train the count forecaster on a data folder, play the
like-for-like arms (``experiments.inventory.count_arms``) over seeds, and write the results.

Work stays on disk as it goes: every finished (arm, seed) is appended to ``runs.jsonl``, and a
rerun with ``resume`` skips those. ``results.json`` (one object per run), ``results.md`` (the
table, paired comparisons by seed, the forecast's held-out calibration per day ahead) and
``compare.png`` are written at the end.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import Progress

ROW_KEYS = (
    ("Shipped", "shipped", 0), ("Wasted", "wasted", 0), ("Stockouts", "stockouts", 0),
    ("% Waste", "waste_percent", 1), ("% Stockouts", "stockout_percent", 1),
    ("Reward", "reward", 0),
)  # fmt: skip


def done_runs(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append_run(path: Path, row: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def _values(rows: list[dict[str, Any]], arm: str, key: str) -> dict[int, float]:
    return {r["seed"]: float(r["metrics"][key]) for r in rows if r["planner"] == arm}


def _horizon(rows: list[dict[str, Any]]) -> int:
    return int(rows[0]["parameters"]["planner"]["horizon"]) if rows else 0


def markdown(rows: list[dict[str, Any]], forecast: dict[str, Any], title: str) -> str:
    """The comparison's page: each arm's totals, the paired differences, the calibration of
    the forecast each arm planned with, and the artifact's own test metrics."""
    arms = list(dict.fromkeys(r["planner"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        f"# {title}",
        "",
        f"{rows[0]['items'] if rows else 0} series, {rows[0]['days'] if rows else 0} test days, "
        f"seeds {', '.join(map(str, seeds))}; mean ± std over seeds, in process "
        "(`caldec inventory compare`).",
        "",
        "| | " + " | ".join(arms) + " |",
        "|---|" + "---:|" * len(arms),
    ]
    for label, key, digits in ROW_KEYS:
        cells = []
        for arm in arms:
            v = np.array(list(_values(rows, arm, key).values()))
            cells.append(f"{v.mean():,.{digits}f} ± {v.std():,.{digits}f}" if v.size else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "Paired by seed (reward; wins out of seeds):", "", *_paired(rows, arms)]
    lines += _served_forecasts(rows, arms)
    if forecast.get("test"):
        lines += _forecast_test(forecast)
    return "\n".join(lines) + "\n"


def _paired(rows: list[dict[str, Any]], arms: list[str]) -> list[str]:
    lines = []
    for a, b in [("calibrated", other) for other in arms if other != "calibrated"]:
        va, vb = _values(rows, a, "reward"), _values(rows, b, "reward")
        common = sorted(set(va) & set(vb))
        if not common or a not in arms:
            continue
        diff = np.array([va[s] - vb[s] for s in common])
        wins = int(np.sum(diff > 0))
        lines.append(
            f"- {a} − {b}: {diff.mean():+,.0f} (calibrated better on {wins} of {len(common)})"
        )
    return lines


def _served_forecasts(rows: list[dict[str, Any]], arms: list[str]) -> list[str]:
    served = [a for a in arms if any("forecast" in r for r in rows if r["planner"] == a)]
    if not served:
        return []
    lines = [
        "",
        "The forecast each calibrated arm planned with, scored on the test days it was used "
        "(eq. 2 per day ahead, mean over seeds):",
        "",
        "| arm | " + " | ".join(f"day {h}" for h in range(_horizon(rows))) + " |",
        "|---|" + "---:|" * _horizon(rows),
    ]
    for arm in served:
        eq2 = np.mean([r["forecast"]["eq2"] for r in rows if r["planner"] == arm], axis=0)
        lines.append(f"| {arm} | " + " | ".join(f"{v:.3f}" for v in eq2) + " |")
    return lines


def _stage(test: dict[str, Any], key: str, stage: str) -> Any:
    """``test``'s ``key`` at ``stage``; artifacts from before the distribution's choice call
    the served distribution ``negbin``."""
    if stage == "served" and f"{key}_served" not in test:
        return test[f"{key}_negbin"]
    return test[f"{key}_{stage}"]


def _choice(forecast: dict[str, Any]) -> list[str]:
    check = forecast.get("distribution_check")
    if not check:
        return []
    rewards = ", ".join(f"{k} {v:,.0f}" for k, v in check["rewards"].items())
    how = ", chosen by" if len(check["rewards"]) > 1 else " (fixed); for it,"
    played_with = check.get("played_with", "copula")  # artifacts from before: the copula
    search = check.get("optimizer", "random_shooting")  # artifacts from before: the paper's
    planner = "the paper's planner's" if search == "random_shooting" else f"the {search} search's"
    lines = [
        "",
        f"Served distribution: **{check['chosen']}**{how} {planner} reward on the "
        f"newest {check['days']} calibration days x {check['series']} series (days ahead "
        f"drawn as {played_with}): {rewards}.",
    ]
    days = check.get("scenarios")
    if days:
        played = ", ".join(f"{k} {v:,.0f}" for k, v in days["rewards"].items())
        lines[-1] += f" Its days ahead: **{days['chosen']}** ({played})."
    return lines


def _forecast_test(forecast: dict[str, Any]) -> list[str]:
    test = forecast["test"]
    name = forecast.get("distribution", "negbin")
    lines = [
        "",
        "Forecast on the test range, per day ahead (0 = the order's day): eq. 2 (0 is "
        "perfect) of the randomized PIT and the share of demand above the 95% quantile "
        f"(5% if calibrated). Raw: the model's own Poisson; served: the calibrated arm's "
        f"distribution ({name}) fit on the calibration days; recalibrated: that through the "
        "served isotonic recalibrators.",
        "",
        "| day ahead | eq. 2 raw | eq. 2 served | eq. 2 recalibrated | > q95 raw | "
        "> q95 served | > q95 recal. | recalibrator served |",
        "|---:|---:|---:|---:|---:|---:|---:|:---|",
    ]
    served = {d["day_ahead"]: d["served"] for d in forecast.get("recalibrator_check", [])}
    for h in range(len(test["eq2_raw"])):
        lines.append(
            f"| {h} | {test['eq2_raw'][h]:.3f} | {_stage(test, 'eq2', 'served')[h]:.3f} | "
            f"{test['eq2_recalibrated'][h]:.3f} | {100 * test['above_q95_raw'][h]:.1f}% | "
            f"{100 * _stage(test, 'above_q95', 'served')[h]:.1f}% | "
            f"{100 * test['above_q95_recalibrated'][h]:.1f}% | "
            f"{'yes' if served.get(h) else 'no (identity)'} |"
        )
    corr = np.array(forecast.get("error_correlation", [[1.0]]))
    off = corr[np.triu_indices_from(corr, 1)] if corr.size > 1 else np.array([0.0])
    return [
        *lines,
        *_choice(forecast),
        "",
        f"Mean log score on the test range: served ({name}) "
        f"{_stage(test, 'log_score', 'served'):.3f}, "
        f"Poisson {test['log_score_poisson']:.3f}. Mean absolute error "
        f"{test['mae']:,.2f} units, against {test['mae_rolling7']:,.2f} for the 7-day mean. "
        f"Correlation of forecast errors across days ahead (normal scores, calibration "
        f"days): {off.min():.2f} to {off.max():.2f}, mean {off.mean():.2f}.",
    ]


def plot(rows: list[dict[str, Any]], forecast: dict[str, Any], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = list(dict.fromkeys(r["planner"] for r in rows))
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    means = [np.mean(list(_values(rows, a, "reward").values())) for a in arms]
    stds = [np.std(list(_values(rows, a, "reward").values())) for a in arms]
    left.bar(range(len(arms)), means, yerr=stds, color="tab:blue")
    left.set_xticks(range(len(arms)), arms, rotation=30, ha="right")
    left.set_ylabel("reward (−waste − stockouts)")
    test = forecast.get("test")
    if test:
        for stage in ("raw", "served", "recalibrated"):
            label = forecast.get("distribution", "negbin") if stage == "served" else stage
            right.plot(_stage(test, "eq2", stage), marker="o", label=label)
        right.set_yscale("log")
        right.set_xlabel("day ahead")
        right.set_ylabel("eq. 2 on the test range")
        right.legend()
    fig.tight_layout()
    path = out / "compare.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(
    rows: list[dict[str, Any]], forecast: dict[str, Any], out: Path, title: str
) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    (out / "forecast.json").write_text(json.dumps(forecast, indent=1))
    (out / "results.md").write_text(markdown(rows, forecast, title))
    return [
        out / "results.json",
        out / "forecast.json",
        out / "results.md",
        plot(rows, forecast, out),
    ]


class ArmFailed(RuntimeError):
    """One arm and seed failed (the message names them); the finished runs are in the log."""


def run_arms(
    names: list[str],
    seeds: int,
    rows: list[dict[str, Any]],
    log: Path,
    play: Callable[[str, int, Progress], dict[str, Any]],
) -> None:
    """Every (arm, seed) not in ``rows`` yet, seed by seed: ``play`` runs one, and its row is
    appended to ``log`` and ``rows`` at once (so ``--resume`` keeps it)."""
    done = {(r["planner"], r["seed"]) for r in rows}
    with Progress() as progress:
        for s in range(seeds):
            for arm in names:
                if (arm, s) in done:
                    continue
                try:
                    row = play(arm, s, progress)
                except Exception as exc:
                    raise ArmFailed(f"arm {arm} seed {s} failed: {exc}") from exc
                append_run(log, row)
                rows.append(row)


def mean_rewards(rows: list[dict[str, Any]], names: list[str]) -> dict[str, float]:
    """Each arm's reward, the mean over its seeds."""
    return {
        a: float(
            sum(r["metrics"]["reward"] for r in rows if r["planner"] == a)
            / max(1, sum(r["planner"] == a for r in rows))
        )
        for a in names
    }
