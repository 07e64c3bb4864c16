"""The report of ``bench/load.py``: the markdown table of every phase, the verdicts against
issue 6's targets, and the throughput and memory plots (also redrawn from ``results.json`` by
``python bench/load.py --plot-only``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

TARGET_RATIO, TARGET_P99_MS = 0.70, 25.0


def mean_max(runs: list[dict[str, Any]], phase: str) -> float:
    """Mean maximum throughput of ``phase`` over its rounds."""
    values = [r["throughput_per_s"] for r in runs if r["phase"] == phase and r["mode"] == "max"]
    return float(np.mean(values))


def table(runs: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| database | workers | endpoint | mode (round) | req/s | vs mean ceiling | p50 ms "
        "| p99 ms | errors | RSS MB start -> end (max) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        mine = [
            r for r in runs if (r["database"], r["workers"]) == (run["database"], run["workers"])
        ]
        ratio = run["throughput_per_s"] / mean_max(mine, "ceiling")
        mode = (
            f"max ({run['round'] + 1})"
            if run["mode"] == "max"
            else f"fixed {run['target_rate']:.0f}/s"
        )
        endpoint = "/bench/parse (ceiling)" if run["phase"] == "ceiling" else "/choose-arm"
        lines.append(
            f"| {run['database']} | {run['workers']} | {endpoint} | {mode} "
            f"| {run['throughput_per_s']:.0f} | {ratio:.0%} | {run['p50_ms']:.1f} "
            f"| {run['p99_ms']:.1f} | {run['error_rate']:.2%} "
            f"| {run['rss_mb_start']:.0f} -> {run['rss_mb_end']:.0f} ({run['rss_mb_max']:.0f}) |"
        )
    return lines


def verdicts(runs: list[dict[str, Any]]) -> list[str]:
    out = []
    configs = sorted({(r["database"], r["workers"]) for r in runs})
    for database, workers in configs:
        mine = [r for r in runs if r["database"] == database and r["workers"] == workers]
        peak = next(r for r in mine if r["phase"] == "choose-arm" and r["mode"] == "max")
        half = next(r for r in mine if r["phase"] == "choose-arm" and r["mode"] == "rate")
        floor = next(r for r in mine if r["phase"] == "ceiling" and r["mode"] == "rate")
        ratio = mean_max(mine, "choose-arm") / mean_max(mine, "ceiling")
        ok_ratio = "meets" if ratio >= TARGET_RATIO else "MISSES"
        ok_p99 = "meets" if half["p99_ms"] < TARGET_P99_MS else "MISSES"
        out.append(
            f"- {database}, {workers} worker(s): {mean_max(mine, 'choose-arm'):.0f} decisions/s, "
            f"{ratio:.0%} of the ceiling's {mean_max(mine, 'ceiling'):.0f}/s "
            f"({ok_ratio} the 70% target); p99 at half the maximum {half['p99_ms']:.1f} ms "
            f"({ok_p99} the 25 ms target; the ceiling at that rate: {floor['p99_ms']:.1f} ms); "
            f"decisions answered 200 {peak['decisions_answered']}, "
            f"found in the database {peak['decisions_logged']}."
        )
    return out


def plots(runs: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    configs = sorted({(r["database"], r["workers"]) for r in runs})
    fig, axes = plt.subplots(2, len(configs), figsize=(4 * len(configs), 7), squeeze=False)
    for col, (database, workers) in enumerate(configs):
        top, bottom = axes[0][col], axes[1][col]
        for run in runs:
            if (run["database"], run["workers"]) != (database, workers):
                continue
            mode = f"max {run['round'] + 1}" if run["mode"] == "max" else "half rate"
            label = f"{run['phase']} {mode}"
            style = "-" if run["phase"] == "choose-arm" else ":"
            seconds = [s["second"] for s in run["series"]]
            top.plot(seconds, [s["ok"] for s in run["series"]], style, label=label, lw=1)
            bottom.plot(seconds, [s["p99_ms"] for s in run["series"]], style, label=label, lw=1)
        top.set(title=f"{database}, {workers} worker(s)", ylabel="answers per second")
        bottom.set(xlabel="second of the phase", ylabel="p99 ms (per second)", yscale="log")
        bottom.axhline(TARGET_P99_MS, color="grey", lw=0.8, ls="--")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        "choose-arm (solid) beside the ceiling (dotted); dashed: the 25 ms p99 target at half rate"
    )
    fig.tight_layout()
    fig.savefig(out / "throughput.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for database, workers in configs:
        series = [
            m for r in runs if r["database"] == database and r["workers"] == workers
            for m in r["memory"]
        ]  # fmt: skip
        ax.plot([m["t"] for m in series], [m["rss_mb"] for m in series],
                label=f"{database} x{workers}")  # fmt: skip
    ax.set(xlabel="seconds since the server started", ylabel="RSS of all server processes (MB)",
           title="server memory over all phases")  # fmt: skip
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "memory.png", dpi=120)
    plt.close(fig)
