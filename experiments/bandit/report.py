"""Table-1-style Markdown from ``results.json`` rows."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from experiments.bandit.policies import BEST_LINUCB, REFERENCE_LINUCB

ORDER = (
    "oracle",
    "random",
    "linucb-a0.1",
    "linucb-a0.3",
    "linucb-a1",
    "linucb-a3",
    BEST_LINUCB,
    "callinucb-iso",
    "callinucb-sig",
    "callinucb-iso-arm",
    "callinucb-sig-arm",
    "callinucb-iso-preq",
    "mabwiser-linucb",
    "mabwiser-lints",
    "vw-squarecb",
    "vw-epsilon",
)


def _policies(results: list[dict[str, Any]]) -> list[str]:
    present = {r["policy"] for r in results}
    return [p for p in ORDER if p in present] + sorted(present - set(ORDER))


def _datasets(results: list[dict[str, Any]]) -> list[str]:
    seen: list[str] = []
    for r in results:
        if r["dataset"] not in seen:
            seen.append(r["dataset"])
    return seen


def _values(results: list[dict[str, Any]], dataset: str, policy: str, key: str) -> list[float]:
    return [
        float(r["metrics"][key])
        for r in sorted(results, key=lambda r: r["seed"])
        if r["dataset"] == dataset and r["policy"] == policy and key in r["metrics"]
    ]


def _cell(values: list[float], digits: int = 1) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values, ddof=1):.{digits}f}"


def _table(
    results: list[dict[str, Any]], key: str, policies: list[str], digits: int = 1, note: str = ""
) -> list[str]:
    header = "| dataset | " + " | ".join(policies) + " |"
    lines = (
        [note, "", header, "|---|" + "---:|" * len(policies)]
        if note
        else [header, "|---|" + "---:|" * len(policies)]
    )
    for dataset in _datasets(results):
        cells = [_cell(_values(results, dataset, p, key), digits) for p in policies]
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    return lines


def _best_alpha(results: list[dict[str, Any]], dataset: str) -> str:
    for r in results:
        if r["dataset"] == dataset and r["policy"] == BEST_LINUCB:
            return f"{r['best_alpha']:g}"
    return "–"


def verdicts(results: list[dict[str, Any]], variant: str, baseline: str) -> list[dict[str, Any]]:
    """Paired (same seed, same row order) difference in cumulative reward, variant - baseline."""
    out = []
    for dataset in _datasets(results):
        a = _values(results, dataset, variant, "cumulative_reward")
        b = _values(results, dataset, baseline, "cumulative_reward")
        if not a or len(a) != len(b):
            continue
        diff = np.array(a) - np.array(b)
        se = float(np.std(diff, ddof=1) / math.sqrt(diff.size)) if diff.size > 1 else float("nan")
        mean = float(diff.mean())
        separated = (se > 0 and abs(mean) > 2 * se) or (se == 0 and mean != 0)
        if diff.size > 1 and separated:
            verdict = "better" if mean > 0 else "worse"
        else:
            verdict = "no clear difference"
        out.append(
            {"dataset": dataset, "mean_difference": mean, "standard_error": se, "verdict": verdict}
        )
    return out


def markdown(results: list[dict[str, Any]], config: Any) -> str:
    policies = _policies(results)
    seeds = len({r["seed"] for r in results})
    main = [p for p in policies if not p.startswith("linucb-a") or p == REFERENCE_LINUCB]
    lines = [
        "# Table 1: contextual bandits, LinUCB vs CalLinUCB vs peers",
        "",
        f"caldec {results[0]['version'] if results else '?'}; {seeds} seeds; horizon "
        f"{config.horizon} rounds (or every row of a smaller set), rows in each seed's random "
        "order. Cells are mean ± std over seeds. LinUCB's alpha grid is 0.1, 0.3, 1, 3; "
        f"`{BEST_LINUCB}` is the grid's best alpha per dataset in hindsight. CalLinUCB runs at "
        "alpha = 1 and holds out 20% of events for its recalibrator (the `-preq` variant trains on "
        "every reward and calibrates prequentially); it refits every 50 calibration rewards.",
        "",
        "## Cumulative reward",
        "",
        *_table(results, "cumulative_reward", main),
        "",
        "## Regret against the oracle (expected reward)",
        "",
        *_table(results, "regret", main),
        "",
        "## Fraction of optimal choices",
        "",
        *_table(results, "optimal_fraction", main, digits=3),
        "",
        "## LinUCB over its alpha grid (cumulative reward)",
        "",
        *_table(results, "cumulative_reward", [p for p in policies if p.startswith("linucb-a")]),
        "",
        "Best alpha in hindsight: "
        + ", ".join(f"{d} {_best_alpha(results, d)}" for d in _datasets(results))
        + ".",
        "",
        "## Calibration error (eq. 2, 20 thresholds) of the reward forecast, second half of rounds",
        "",
        "Prequential PIT of each observed reward under the Gaussian that chose its arm; "
        "`raw` before and `recal` after the recalibrator in force at that round.",
        "",
    ]
    cal_policies = [p for p in policies if p.startswith("callinucb")]
    header = ["| dataset | linucb-a1 raw |"] + [f" {p} raw | {p} recal |" for p in cal_policies]
    lines.append("".join(header))
    lines.append("|---|---:|" + "---:|---:|" * len(cal_policies))
    for dataset in _datasets(results):
        cells = [_cell(_values(results, dataset, REFERENCE_LINUCB, "calibration_error_raw"), 4)]
        for p in cal_policies:
            cells.append(_cell(_values(results, dataset, p, "calibration_error_raw"), 4))
            cells.append(_cell(_values(results, dataset, p, "calibration_error_recalibrated"), 4))
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Wall time per 1,000 decisions (ms, select + update and bookkeeping, in process)",
        "",
        *_table(results, "ms_per_1000_decisions", [p for p in policies if p != BEST_LINUCB]),
        "",
        "## Does CalLinUCB beat LinUCB?",
        "",
        "Paired difference in cumulative reward over seeds (CalLinUCB - LinUCB); `better` or "
        "`worse` when the mean difference is more than two standard errors from zero.",
        "",
        "| dataset | variant | vs | difference | s.e. | verdict |",
        "|---|---|---|---:|---:|---|",
    ]
    for variant in cal_policies:
        for baseline in (REFERENCE_LINUCB, BEST_LINUCB):
            for v in verdicts(results, variant, baseline):
                lines.append(
                    f"| {v['dataset']} | {variant} | {baseline} | "
                    f"{v['mean_difference']:.1f} | {v['standard_error']:.1f} | "
                    f"{v['verdict']} |"
                )
    lines += ["", "Plots: `regret_curves.png`, `reliability.png`, `figure4.png`.", ""]
    return "\n".join(lines)
