"""docs/ope's UCI check: can the estimators tell other policies' values from a real log?

1. An epsilon-greedy CalLinUCB policy plays a UCI classification stream through the HTTP API
   (``experiments.bandits.replay``: every round ``/choose-arm`` then ``/webhooks/reward``), and
   its log comes back through ``GET /policies/{name}/log?format=obp``.
2. Each candidate (LinUCB at several alphas, greedy, softmax, the logging policy itself,
   uniform) is played along that log (``models.bandits.offline``: it learns the logged
   rewards) and valued by DM, IPS, SNIPS and DR with bootstrap intervals.
3. A classification stream knows every arm's reward at every round, so two truths exist:
   * ``on_policy``: the candidate run on-policy on the same rows (it learns from its own
     choices), the value the issue asks for;
   * ``target``: ``mean_i sum_a pi_i(a) r_i(a)`` for the distributions ``pi_i`` the candidate
     had along the log: exactly what the estimators estimate. The gap between the two is how
     differently a policy learns from another policy's choices than from its own.
   The table gives each estimator's relative error against both.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console

from caldec import __version__
from caldec.experiments.bandits.caldec_runner import run_caldec
from caldec.experiments.bandits.policies import PolicySpec
from caldec.experiments.bandits.replay import replay
from caldec.models.bandits.offline import candidate_distribution
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.datasets.bandit_tasks import BanditTask
from caldec.models.ope.estimators import BootstrapConfig, evaluate_candidate
from caldec.models.ope.logs import read_obp
from caldec.models.ope.reward_model import cross_fitted_rewards

LOGGING = {"algorithm": "callinucb", "alpha": 1.0, "exploration": "epsilon", "epsilon": 0.1}
CANDIDATES: dict[str, dict[str, Any]] = {
    "logging (callinucb eps 0.1)": LOGGING,
    "callinucb eps 0.2": {**LOGGING, "epsilon": 0.2},
    "linucb a0.1 eps 0.1": {"algorithm": "linucb", "alpha": 0.1, "exploration": "epsilon"},
    "linucb a1 eps 0.1": {"algorithm": "linucb", "alpha": 1.0, "exploration": "epsilon"},
    "linucb a0.3": {"algorithm": "linucb", "alpha": 0.3},
    "linucb a1": {"algorithm": "linucb", "alpha": 1.0},
    "linucb a3": {"algorithm": "linucb", "alpha": 3.0},
    "greedy": {"algorithm": "linucb", "alpha": 0.0},
    "softmax T0.05": {
        "algorithm": "linucb", "alpha": 0.0, "exploration": "softmax", "temperature": 0.05,
    },
    "uniform": {"algorithm": "uniform"},
}  # fmt: skip
ESTIMATORS = ("dm", "ips", "snips", "dr")


@dataclass(frozen=True)
class CheckConfig:
    url: str
    out: Path
    seed: int = 0
    resamples: int = 300


def _inline(params: dict[str, Any]) -> dict[str, Any]:
    """CalLinUCB refits at fixed rewards (``refit_mode="inline"``), so the HTTP run, the
    in-process run and the candidate's replay along the log agree."""
    return {**params, "refit_mode": "inline"} if params["algorithm"] == "callinucb" else params


def _fetch_log(url: str, name: str, path: Path) -> None:
    query = {"format": "obp"}
    with (
        httpx.Client(base_url=url, timeout=120) as client,
        path.open("wb") as handle,
        client.stream("GET", f"/policies/{name}/log", params=query) as response,
    ):
        response.raise_for_status()
        for chunk in response.iter_bytes():
            handle.write(chunk)


def _logged(task: BanditTask, config: CheckConfig, console: Console) -> tuple[Path, dict[str, Any]]:
    """The logging policy's log of ``task`` replayed over HTTP and exported as OBP lines, and
    what the replay measured; a log replayed before a failed run is reused."""
    log_path = config.out / "logs" / f"{task.name}-s{config.seed}.jsonl"
    meta_path = log_path.with_suffix(".json")
    if log_path.exists() and meta_path.exists():  # replayed before this run failed: reuse it
        meta = json.loads(meta_path.read_text())
        console.print(f"{task.name}: reusing the log replayed earlier ({log_path})")
    else:
        name = f"ope-{task.name}-s{config.seed}-{int(time.time())}"
        spec = PolicySpec("callinucb-eps0.1", "caldec", _inline(LOGGING))
        replayed = replay(config.url, task, spec, config.seed, name, console=console)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        _fetch_log(config.url, name, log_path)
        meta = {
            "name": name,
            "rounds_per_second": replayed["metrics"]["rounds_per_second"],
            "matches_in_process": replayed["matches_in_process"],
        }
        meta_path.write_text(json.dumps(meta))
    return log_path, meta


def check_dataset(
    task: BanditTask, config: CheckConfig, console: Console | None = None
) -> dict[str, Any]:
    console = console or Console()
    log_path, meta = _logged(task, config, console)
    name = meta["name"]
    log = read_obp(log_path)
    if log.n != task.n_rounds:
        raise RuntimeError(
            f"the exported log has {log.n} rounds, the replay played {task.n_rounds}"
        )
    feedback = log.feedback()
    rng = np.random.default_rng(config.seed)
    q = cross_fitted_rewards(log.contexts, log.actions, log.rewards, log.n_actions, rng=rng)
    bootstrap = BootstrapConfig(n_resamples=config.resamples, seed=config.seed)
    rows = []
    for label, params in CANDIDATES.items():
        start = time.perf_counter()
        slug = "".join(c if c.isalnum() or c in "._-" else "-" for c in label)
        uniform = params["algorithm"] == "uniform"
        dist = candidate_distribution(None if uniform else PolicyConfig(**_inline(params)), log)
        target = float(np.mean(np.sum(dist * task.rewards, axis=1)))
        if uniform:
            on_policy = float(task.rewards.mean())
        else:
            trace = run_caldec(
                task, PolicySpec(slug, "caldec", _inline(params)), config.seed, slug,
                event_prefix=name,
            )  # fmt: skip
            on_policy = float(task.rewards[np.arange(task.n_rounds), trace.chosen].mean())
        evaluated = evaluate_candidate(feedback, dist, q, ESTIMATORS, bootstrap)
        rows.append(
            {
                "candidate": label,
                "params": params,
                "on_policy": on_policy,
                "target": target,
                "estimates": evaluated["estimates"],
                "warnings": evaluated["diagnostics"]["warnings"],
                "seconds": time.perf_counter() - start,
            }
        )
        console.print(f"{task.name} {label}: on-policy {on_policy:.4f}, target {target:.4f}")
    return {
        "dataset": task.name,
        "seed": config.seed,
        "rounds": task.n_rounds,
        "n_actions": len(task.arms),
        "logging_policy": LOGGING,
        "logged_value": float(log.rewards.mean()),
        "http": {
            "rounds_per_second": meta["rounds_per_second"],
            "matches_in_process": meta["matches_in_process"],
        },
        "candidates": rows,
        "version": __version__,
    }


def _rel(value: float | None, truth: float) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    return f"{(value - truth) / abs(truth):+.1%}" if truth else f"{value - truth:+.4f}"


def markdown(results: list[dict[str, Any]]) -> str:
    lines = ["# Off-policy evaluation on UCI replays", ""]
    for res in results:
        lines += [
            f"## {res['dataset']} ({res['rounds']} rounds, {res['n_actions']} arms, seed "
            f"{res['seed']})",
            "",
            f"Logged by epsilon-greedy CalLinUCB (epsilon 0.1) through the HTTP API; its "
            f"mean reward {res['logged_value']:.4f}. Relative error of each estimate against "
            "the candidate's on-policy value (and, in brackets, against the value of the "
            "distributions it had along the log, which is what the estimators estimate).",
            "",
            "| candidate | on-policy | along the log | DM | IPS | SNIPS | DR | SNIPS 95% "
            "interval | ESS |",
            "|---|---:|---:|---:|---:|---:|---:|---|---:|",
        ]
        for row in res["candidates"]:
            est = row["estimates"]
            cells = [
                f"{_rel(est[e]['value'], row['on_policy'])} "
                f"({_rel(est[e]['value'], row['target'])})"
                for e in ESTIMATORS
            ]
            sn = est["snips"]
            lines.append(
                f"| {row['candidate']} | {row['on_policy']:.4f} | {row['target']:.4f} | "
                + " | ".join(cells)
                + f" | [{sn['low']:.4f}, {sn['high']:.4f}] | {sn['ess']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(6 * len(results), 5), squeeze=False)
    for ax, res in zip(axes[0], results, strict=True):
        rows = res["candidates"]
        y = np.arange(len(rows))
        ax.scatter([r["on_policy"] for r in rows], y, marker="x", color="black",
                   label="on-policy truth", zorder=3)  # fmt: skip
        ax.scatter([r["target"] for r in rows], y, marker="|", s=200, color="grey",
                   label="along the log", zorder=3)  # fmt: skip
        for j, e in enumerate(("snips", "dr")):
            vals = [r["estimates"][e] for r in rows]
            ax.errorbar(
                [v["value"] for v in vals], y + 0.15 * (j + 1),
                xerr=[[v["value"] - v["low"] for v in vals],
                      [v["high"] - v["value"] for v in vals]],
                fmt="o", ms=4, capsize=2, label=e.upper(),
            )  # fmt: skip
        ax.set_yticks(y, [r["candidate"] for r in rows])
        ax.invert_yaxis()
        ax.set_xlabel("mean reward per round")
        ax.set_title(f"{res['dataset']}: estimates with 95% intervals")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(results: list[dict[str, Any]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(markdown(results))
    plot(results, out / "uci.png")


class CheckFailed(RuntimeError):
    """One set's check failed (the message names the set); the finished sets are written."""


def run_checks(
    datasets: list[str], config: CheckConfig, dirs: list[Path], horizon: int, resume: bool
) -> list[dict[str, Any]]:
    """Check each set in turn (``check_dataset``), writing ``config.out`` after every set so a
    failure keeps the finished ones; ``resume`` keeps the sets already in its results.json.
    The exported logs are removed at the end (large, and made again by a rerun)."""
    from caldec.experiments.bandits.bench import make_task
    from caldec.experiments.bandits.replay import ReplayError
    from caldec.models.datasets.bandit_tables import load_table

    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    results: list[dict[str, Any]] = json.loads(path.read_text()) if resume and path.exists() else []
    done = {r["dataset"] for r in results}
    for name in datasets:
        if name in done:
            continue
        try:
            task = make_task(name, load_table(name, dirs, None), config.seed, horizon)
            results.append(check_dataset(task, config))
        except (ReplayError, OSError, ValueError) as exc:
            raise CheckFailed(f"{name}: {exc}") from exc
        write(results, out)
    logs = out / "logs"
    for done_log in logs.glob("*"):
        done_log.unlink()
    if logs.exists():
        logs.rmdir()
    return results
