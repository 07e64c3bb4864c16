"""An evaluation's result as files a person reads: ``results.json``, ``results.md`` (one row per
candidate and estimator) and ``ope.png`` (each estimate with its interval)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from caldec.models.ope.estimators import SUPPORT_TOLERANCE

NAMES = {"dm": "DM", "ips": "IPS", "snips": "SNIPS", "dr": "DR"}


def markdown(result: dict[str, Any], title: str = "Off-policy evaluation") -> str:
    level = None
    lines = [
        f"# {title}",
        "",
        f"{result['n_rounds']} logged rounds, {result['n_actions']} actions; the logging "
        f"policy's own mean reward: {result['logged_value']:.4f}; smallest propensity "
        f"{result['min_pscore']:.3g}.",
        "",
    ]
    for note in result.get("notes", []):
        lines.append(f"- note: {note}")
    rows = []
    for cand in result["candidates"]:
        support = 1.0 - cand["diagnostics"].get("unsupported_mass", 0.0)
        for name, est in cand["estimates"].items():
            level = est["level"]
            interval = f"[{est['low']:.4f}, {est['high']:.4f}]"
            if not est.get("trusted", True):  # a number, but no confidence in it (warnings)
                interval = "not trusted"
            rows.append(
                f"| {cand['name']} | {NAMES.get(name, name)} | {est['value']:.4f} | "
                f"{interval} | {est['ess']:.0f} | {support:.1%} |"
            )
    pct = "" if level is None else f" ({level:.0%})"
    lines += [
        "",
        f"| candidate | estimator | value | interval{pct} | effective n | support |",
        "|---|---|---:|---|---:|---:|",
        *rows,
        "",
        "Support: the share of the candidate's probability on actions the logger could have "
        f"chosen in the same round; below {1 - SUPPORT_TOLERANCE:.0%} no estimate is trusted.",
        "",
    ]
    for cand in result["candidates"]:
        for warning in cand["diagnostics"]["warnings"]:
            lines.append(f"- {cand['name']}: {warning}")
    return "\n".join(lines).rstrip() + "\n"


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cands = result["candidates"]
    fig, ax = plt.subplots(figsize=(7, 0.6 + 0.5 * len(cands) * 4))
    labels, y = [], 0
    for cand in cands:
        for name, est in cand["estimates"].items():
            label = f"{cand['name']} {NAMES.get(name, name)}"
            if est.get("trusted", True):
                ax.errorbar(
                    est["value"], y,
                    xerr=[[est["value"] - est["low"]], [est["high"] - est["value"]]],
                    fmt="o", capsize=3,
                )  # fmt: skip
            else:  # no interval: the candidate acts where the logger could not
                ax.plot(est["value"], y, "x", color="grey")
                label += " (not trusted)"
            labels.append(label)
            y += 1
    ax.axvline(result["logged_value"], color="grey", ls="--", label="logging policy (on-policy)")
    ax.set_yticks(range(len(labels)), labels)
    ax.invert_yaxis()
    ax.set_xlabel("estimated value (mean reward per round)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(result: dict[str, Any], out: Path, title: str = "Off-policy evaluation") -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "results.md").write_text(markdown(result, title))
    plot(result, out / "ope.png")
