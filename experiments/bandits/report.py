"""Table-1-style Markdown from ``results.json`` rows."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from caldec.experiments.bandits.policies import (
    ABLATIONS,
    ALPHAS,
    BEST_CALLINUCB,
    BEST_LINUCB,
    REFERENCE_CALLINUCB,
    REFERENCE_LINUCB,
)

ORDER = (
    "oracle",
    "random",
    "linucb-a0.1",
    "linucb-a0.3",
    "linucb-a1",
    "linucb-a3",
    BEST_LINUCB,
    "linucb-noise-a1",
    "callinucb-a0.1",
    "callinucb-a0.3",
    "callinucb-a1",
    "callinucb-a3",
    BEST_CALLINUCB,
    *ABLATIONS,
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


def _best_alpha(results: list[dict[str, Any]], dataset: str, label: str = BEST_LINUCB) -> str:
    for r in results:
        if r["dataset"] == dataset and r["policy"] == label:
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


def _paired_lines(results: list[dict[str, Any]], pairs: list[tuple[str, str]]) -> list[str]:
    lines = [
        "| dataset | policy | vs | policy's reward | vs's reward | difference | s.e. | verdict |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for variant, baseline in pairs:
        for v in verdicts(results, variant, baseline):
            a = np.mean(_values(results, v["dataset"], variant, "cumulative_reward"))
            b = np.mean(_values(results, v["dataset"], baseline, "cumulative_reward"))
            lines.append(
                f"| {v['dataset']} | {variant} | {baseline} | {a:.1f} | {b:.1f} | "
                f"{v['mean_difference']:+.1f} | {v['standard_error']:.1f} | {v['verdict']} |"
            )
    return lines


def done_check(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per dataset: ``callinucb-a1`` against ``linucb-a1`` (paired) and against the best alpha
    of LinUCB in hindsight (relative gap of the mean cumulative reward)."""
    rows = []
    against_a1 = {v["dataset"]: v for v in verdicts(results, REFERENCE_CALLINUCB, REFERENCE_LINUCB)}
    for dataset in _datasets(results):
        cal = _values(results, dataset, REFERENCE_CALLINUCB, "cumulative_reward")
        best = _values(results, dataset, BEST_LINUCB, "cumulative_reward")
        if not cal or not best or dataset not in against_a1:
            continue
        v = against_a1[dataset]
        gap = (np.mean(cal) - np.mean(best)) / abs(np.mean(best))
        rows.append(
            {
                "dataset": dataset,
                "difference_vs_a1": v["mean_difference"],
                "standard_error": v["standard_error"],
                "at_least_as_good_as_a1": v["mean_difference"] >= 0,
                "within_two_se_of_a1": v["mean_difference"] >= -2 * v["standard_error"],
                "gap_to_best_alpha": float(gap),
                "within_3_percent_of_best": bool(gap >= -0.03),
            }
        )
    return rows


def markdown(results: list[dict[str, Any]], config: Any, written: list[str] | None = None) -> str:
    """Table 1's page: the reward tables, the tuning check, the paired comparisons, the
    calibration, the effective z and the timings."""
    policies = _policies(results)
    grid = {f"linucb-a{a:g}" for a in ALPHAS} | {f"callinucb-a{a:g}" for a in ALPHAS}
    main = [p for p in policies if p not in grid or p in (REFERENCE_LINUCB, REFERENCE_CALLINUCB)]
    lines = [
        *_header(results, config),
        "## Cumulative reward",
        "",
        *_table(results, "cumulative_reward", main),
        "",
        *_tuning_check(results),
        *_comparisons(results, policies),
        "## The alpha grids (cumulative reward)",
        "",
        *_table(results, "cumulative_reward", [p for p in policies if p in grid]),
        "",
        "## Regret against the oracle (expected reward)",
        "",
        *_table(results, "regret", main),
        "",
        "## Fraction of optimal choices",
        "",
        *_table(results, "optimal_fraction", main, digits=3),
        "",
        *_calibration(results, policies),
        "## Wall time per 1,000 decisions (ms, select + update and bookkeeping, in process)",
        "",
        *_table(
            results,
            "ms_per_1000_decisions",
            [p for p in policies if p not in (BEST_LINUCB, BEST_CALLINUCB)],
        ),
        "",
    ]
    plots = [w for w in (written or []) if w.endswith(".png")]
    if plots:
        lines += ["Plots: " + ", ".join(f"`{p}`" for p in plots) + ".", ""]
    return "\n".join(lines)


def _header(results: list[dict[str, Any]], config: Any) -> list[str]:
    seeds = len({r["seed"] for r in results})
    return [
        "# Table 1: contextual bandits, LinUCB vs CalLinUCB vs peers",
        "",
        f"caldec {results[0]['version'] if results else '?'}; {seeds} seeds; horizon "
        f"{config.horizon} rounds (or every row of a smaller set), rows in each seed's random "
        "order, every policy of a seed on the same rows, event ids and tie-break draws "
        "(paired). Cells are mean ± std over seeds. LinUCB and CalLinUCB run on the alpha grid "
        f"0.1, 0.3, 1, 3; `{BEST_LINUCB}` and `{BEST_CALLINUCB}` are each grid's best alpha per "
        "dataset in hindsight. `callinucb-a1` is the shipped default (prequential calibration "
        "of the Gaussian predictive forecast, one isotonic recalibrator, the `quantile` score, "
        "a refit every 50 rewards); the other `callinucb-*` rows are ablations at alpha 1.",
        "",
    ]


def _tuning_check(results: list[dict[str, Any]]) -> list[str]:
    lines = [
        "## Does CalLinUCB(alpha 1) replace tuning alpha?",
        "",
        "`callinucb-a1` against `linucb-a1` (paired difference over seeds, with its standard "
        "error) and against LinUCB's best alpha in hindsight (relative gap of the means).",
        "",
        "| dataset | vs linucb-a1 | s.e. | at least as good | gap to linucb-best | within 3% |",
        "|---|---:|---:|---|---:|---|",
    ]
    for row in done_check(results):
        lines.append(
            f"| {row['dataset']} | {row['difference_vs_a1']:+.1f} | {row['standard_error']:.1f} "
            f"| {'yes' if row['at_least_as_good_as_a1'] else 'no'} | "
            f"{100 * row['gap_to_best_alpha']:+.1f}% | "
            f"{'yes' if row['within_3_percent_of_best'] else 'no'} |"
        )
    return [*lines, ""]


def _comparisons(results: list[dict[str, Any]], policies: list[str]) -> list[str]:
    datasets = _datasets(results)
    return [
        "## CalLinUCB(alpha) against LinUCB(alpha), paired, and best against best",
        "",
        "`better` or `worse` when the mean paired difference is more than two standard errors "
        "from zero.",
        "",
        *_paired_lines(
            results,
            [(f"callinucb-a{a:g}", f"linucb-a{a:g}") for a in ALPHAS]
            + [(BEST_CALLINUCB, BEST_LINUCB)],
        ),
        "",
        "Best alpha in hindsight, LinUCB: "
        + ", ".join(f"{d} {_best_alpha(results, d)}" for d in datasets)
        + "; CalLinUCB: "
        + ", ".join(f"{d} {_best_alpha(results, d, BEST_CALLINUCB)}" for d in datasets)
        + ".",
        "",
        "## Ablations against the shipped CalLinUCB (alpha 1, paired)",
        "",
        *_paired_lines(
            results,
            [(p, REFERENCE_CALLINUCB) for p in policies if p in ABLATIONS]
            + [("linucb-noise-a1", REFERENCE_CALLINUCB)],
        ),
        "",
    ]


def _calibration(results: list[dict[str, Any]], policies: list[str]) -> list[str]:
    lines = [
        "## Calibration error (eq. 2, 20 thresholds) of the predictive forecast, second half",
        "",
        "PIT of each observed reward under the forecast that chose its arm, made before the "
        "reward was learned (randomised PIT of the Bernoulli forecast where `auto` chose "
        "binary); `raw` before and `recal` after the recalibrator in force at that round.",
        "",
    ]
    cal_policies = [p for p in policies if p.startswith("callinucb") and p != BEST_CALLINUCB]
    lines.append("| dataset |" + "".join(f" {p} raw | {p} recal |" for p in cal_policies))
    lines.append("|---|" + "---:|---:|" * len(cal_policies))
    for dataset in _datasets(results):
        cells = []
        for p in cal_policies:
            cells.append(_cell(_values(results, dataset, p, "calibration_error_raw"), 4))
            cells.append(_cell(_values(results, dataset, p, "calibration_error_recalibrated"), 4))
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    return [
        *lines,
        "",
        "## Effective z of CalLinUCB after its last refit, at each alpha",
        "",
        "The recalibrated optimism in posterior standard deviations of the mean (mean over "
        "arms); it equals alpha when the forecast was already calibrated.",
        "",
        *_table(
            results,
            "effective_z_mean",
            [p for p in cal_policies if p.startswith("callinucb-a")],
            digits=2,
        ),
        "",
    ]
