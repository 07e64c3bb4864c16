"""The inventory replay's results: the Table-2-style Markdown table, the forecast's calibration
per day ahead on the test range, and the plots (``orders.png``, ``reliability.png``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from caldec.models.calibration.metrics import calibration_error, gaussian_pit, reliability_curve
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.inventory.count_distribution import randomized_pit

PLANNERS = ("calibrated", "uncalibrated", "heuristic", "oracle", "calibrated-refit")


def run_calendar(rows: list[dict[str, Any]]) -> Calendar:
    """The calendar the rows were replayed on (the paper's for rows made before it was kept)."""
    stored = rows[0]["parameters"].get("calendar") if rows else None
    return Calendar(**stored) if isinstance(stored, dict) else PAPER


def _planners(rows: list[dict[str, Any]]) -> list[str]:
    present = {r["planner"] for r in rows}
    return [p for p in PLANNERS if p in present] + sorted(present - set(PLANNERS))


def markdown(rows: list[dict[str, Any]]) -> str:
    planners = _planners(rows)
    seeds = sorted({r["seed"] for r in rows})
    items = rows[0]["items"] if rows else 0
    calendar = run_calendar(rows)

    def cell(planner: str, key: str, digits: int = 0) -> str:
        values = [
            r["metrics"][key] for r in rows if r["planner"] == planner and key in r["metrics"]
        ]
        if not values:
            return "-"
        mean = float(np.mean(values))
        spread = f" ± {np.std(values, ddof=1):,.{digits}f}" if len(values) > 1 else ""
        return f"{mean:,.{digits}f}{spread}"

    runs = {p: sum(r["planner"] == p for r in rows) for p in planners}
    lines = [
        f"Units over {items} items and the test period ({calendar.test_start}.."
        f"{calendar.test_end}), mean ± std over seeds ({len(seeds)} in all; runs per planner: "
        + ", ".join(f"{p} {n}" for p, n in runs.items())
        + "), through the HTTP API (the oracle in process).",
        "",
        "| | " + " | ".join(p.capitalize() for p in planners) + " |",
        "|---|" + "---:|" * len(planners),
    ]
    for label, key, digits in (
        ("Shipped", "shipped", 0),
        ("Wasted", "wasted", 0),
        ("Stockouts", "stockouts", 0),
        ("% Waste", "waste_percent", 1),
        ("% Stockouts", "stockout_percent", 1),
        ("Reward", "reward", 0),
        ("/orders p50 ms (all items)", "orders_p50_ms", 0),
        ("/orders p99 ms (all items)", "orders_p99_ms", 0),
    ):
        lines.append(f"| {label} | " + " | ".join(cell(p, key, digits) for p in planners) + " |")
    return "\n".join(lines) + "\n"


def _pits(
    rows: list[dict[str, Any]], panel: SalesPanel
) -> tuple[list[np.ndarray[Any, Any]], list[np.ndarray[Any, Any]]] | None:
    """Per day ahead, the raw PIT of every forecast the first calibrated run was given whose
    target day lies in the panel, and the month of that target day."""
    runs = [r for r in rows if r["planner"] == "calibrated" and "trace" in r]
    if not runs or "loc" not in runs[0]["trace"]:
        return None
    run = min(runs, key=lambda r: r["seed"])
    days = np.flatnonzero(run_calendar(rows).test_days(panel.dates))
    loc, scale = np.array(run["trace"]["loc"]), np.array(run["trace"]["scale"])  # (T, I, H)
    sizes = run["trace"].get("size") or None  # a count-gbm model's negative binomials
    size = None
    if sizes is not None:
        size = np.array([[[np.inf if v is None else v for v in i] for i in d] for d in sizes])
    rng = np.random.default_rng(0)
    pits, months = [], []
    for h in range(loc.shape[2]):
        target = days + h
        inside = target < panel.dates.size
        y = np.round(panel.demand[target[inside]])  # (T', I)
        if size is None:
            pits.append(gaussian_pit(loc[inside, :, h], scale[inside, :, h], y).ravel())
        else:  # the randomized PIT of the negative binomial with mean loc
            pits.append(randomized_pit(y, loc[inside, :, h], size[inside, :, h], rng).ravel())
        month = panel.dates[target[inside]].month.to_numpy()
        months.append(np.repeat(month, y.shape[1]))
    return pits, months


def calibration(
    rows: list[dict[str, Any]], panel: SalesPanel, recalibrators: list[Any] | None
) -> list[dict[str, Any]]:
    """Per day ahead (0 = the order's day): eq. 2 of the raw and recalibrated forecasts on the
    test range, and how often demand fell above their 95% quantile (5% when calibrated),
    overall and per month."""
    found = _pits(rows, panel)
    if found is None:
        return []
    out = []
    for h, (raw, month) in enumerate(zip(*found, strict=True)):
        recal = recalibrators[h] if recalibrators else None
        adjusted = recal.transform(raw) if recal is not None else raw
        entry: dict[str, Any] = {
            "day_ahead": h,
            "n": int(raw.size),
            "raw": calibration_error(raw),
            "recalibrated": calibration_error(adjusted),
            "above_q95_raw": float(np.mean(raw > 0.95)),
            "above_q95_recalibrated": float(np.mean(adjusted > 0.95)),
            "below_q05_recalibrated": float(np.mean(adjusted < 0.05)),
        }
        entry["above_q95_recalibrated_by_month"] = {
            int(m): float(np.mean(adjusted[month == m] > 0.95)) for m in np.unique(month)
        }
        out.append(entry)
    return out


def calibration_markdown(summary: list[dict[str, Any]]) -> str:
    if not summary:
        return ""
    months = sorted({m for s in summary for m in s["above_q95_recalibrated_by_month"]})
    lines = [
        "Forecast calibration on the test range, per day ahead (0 = the order's day), the "
        "calibrated run of the first seed: eq. 2 (0 is perfect) and the share of days whose "
        "demand fell above the forecast's 95% quantile (5% if calibrated). Raw is the Gaussian "
        "the calibrated planner was given before its isotonic recalibrators: MC dropout's, its "
        "std times the model's variance scale where the artifact has one.",
        "",
        "| day ahead | n | eq. 2 raw | eq. 2 recalibrated | > q95 raw | > q95 recal. | "
        + " | ".join(f"> q95 recal., month {m}" for m in months)
        + " |",
        "|---:|---:|---:|---:|---:|---:|" + "---:|" * len(months),
    ]
    for s in summary:
        by_month = s["above_q95_recalibrated_by_month"]
        lines.append(
            f"| {s['day_ahead']} | {s['n']:,} | {s['raw']:.3f} | {s['recalibrated']:.3f} | "
            f"{100 * s['above_q95_raw']:.1f}% | {100 * s['above_q95_recalibrated']:.1f}% | "
            + " | ".join(f"{100 * by_month.get(m, float('nan')):.1f}%" for m in months)
            + " |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], panel: SalesPanel, out: Path, n_items: int = 4) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    days = panel.dates[run_calendar(rows).test_days(panel.dates)]
    first = min(x["seed"] for x in rows)
    runs = {r["planner"]: r for r in rows if r["seed"] == first and "trace" in r}
    shown = min(n_items, len(panel.items))
    fig, axes = plt.subplots(shown, 1, figsize=(11, 2.8 * shown), squeeze=False)
    demand_rows = np.flatnonzero(panel.dates.isin(days))
    for k in range(shown):
        ax = axes[k, 0]
        ax.plot(days, panel.demand[demand_rows, k], color="black", label="demand (sales)")
        for planner, run in runs.items():
            orders = np.array(run["trace"]["orders"])[:, k]
            line = ax.step(days, orders, where="post", label=f"{planner}: order")[0]
            if "inventory" in run["trace"]:
                stock = np.array(run["trace"]["inventory"])[:, k]
                ax.plot(days, stock, linestyle=":", color=line.get_color(),
                        label=f"{planner}: stock at the start of the day")  # fmt: skip
        calibrated = runs.get("calibrated")
        if calibrated is not None and "loc" in calibrated["trace"]:
            mean = np.array(calibrated["trace"]["loc"])[:, k, 0]
            std = np.array(calibrated["trace"]["scale"])[:, k, 0]
            ax.fill_between(days, mean - 1.645 * std, mean + 1.645 * std, alpha=0.2,
                            label="forecast given, 90% (before isotonic)")  # fmt: skip
        ax.set_title(f"item {panel.items[k]}")
    axes[0, 0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(out / "orders.png", dpi=90)
    plt.close(fig)
    return "orders.png"


def reliability(
    rows: list[dict[str, Any]], panel: SalesPanel, out: Path, recalibrators: list[Any] | None
) -> str | None:
    """Reliability curves of the forecasts the calibrated run was given, per day ahead: the
    Gaussians before the isotonic recalibrators (left: MC dropout's, variance-scaled where the
    artifact has a scale) and after them (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = _pits(rows, panel)
    if found is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharey=True)
    for ax, title in zip(axes, ("raw (before isotonic)", "recalibrated"), strict=True):
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        for h, raw in enumerate(found[0]):
            recal = recalibrators[h] if recalibrators else None
            pit = raw if title.startswith("raw") or recal is None else recal.transform(raw)
            levels, observed = reliability_curve(pit)
            ax.plot(levels, observed, marker="o", markersize=2,
                    label=f"day ahead {h} (eq. 2: {calibration_error(pit):.3f})")  # fmt: skip
        ax.set_title(f"{title}, test period")
        ax.set_xlabel("expected quantile p")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("observed frequency")
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=100)
    plt.close(fig)
    return "reliability.png"


def write(
    rows: list[dict[str, Any]],
    panel: SalesPanel,
    out: Path,
    console: Console,
    recalibrators: list[Any] | None = None,
) -> None:
    """``results.json`` (one object per run, without its trace, which stays in
    ``runs.jsonl``), ``calibration.json`` (the forecast's calibration per day ahead),
    ``results.md`` and the plots."""
    out.mkdir(parents=True, exist_ok=True)
    summary = calibration(rows, panel, recalibrators)
    slim = [{k: v for k, v in r.items() if k != "trace"} for r in rows]
    (out / "results.json").write_text(json.dumps(slim, indent=1))
    (out / "calibration.json").write_text(json.dumps(summary, indent=1))
    text = markdown(rows) + "\n" + calibration_markdown(summary)
    (out / "results.md").write_text(text)
    made = [plot(rows, panel, out), reliability(rows, panel, out, recalibrators)]
    console.print(text)
    written = ("results.json", "calibration.json", "results.md", *made)
    files = ", ".join(str(out / m) for m in written if m)
    console.print(f"wrote {files}")
