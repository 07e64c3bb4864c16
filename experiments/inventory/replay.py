"""``caldec replay inventory``: the test period, day by day, for every item, through the HTTP API.

The client plays the store: it keeps each item's inventory by age, asks ``POST /order`` with the
state and the last 40 days of sales, then plays the day with the historical sales as demand on
the exact simulator (random issuing, seeded), and reports the outcome to ``POST
/webhooks/sales``. Items of one day go out ``concurrency`` at a time. Results: one row per planner
and seed (shipped = units ordered, wasted, stock-outs, reward), a Table-2-style Markdown table and
plots.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from models import __version__
from models.datasets.favorita import PAPER, Calendar, SalesPanel
from models.inventory.perishable import step

HISTORY_DAYS = 40


class ReplayError(RuntimeError):
    pass


class RunLog:
    """``OUT/runs.jsonl``: each planner-seed run written the moment it finishes, so a failed or
    interrupted replay keeps the work done (``caldec replay inventory --resume``).

    A ``started`` line marks each attempt: a run retried after a failure takes new event ids
    (the server refuses a logged event id twice), ``{run}-{planner}-s{seed}-a{attempt}-...``;
    each finished row records its ``event_prefix`` (what ``GET /inventory/kpis`` filters on).
    A last line cut short by a crash is dropped; without ``resume`` a file that already holds
    finished runs is refused rather than emptied.
    """

    def __init__(self, path: Path, *, resume: bool) -> None:
        self.path = path
        self.done: dict[tuple[str, int], dict[str, Any]] = {}
        self.attempts: dict[tuple[str, int], int] = {}
        records = self._read() if path.is_file() else []
        finished = sum(1 for r in records if "started" not in r)
        if not resume:
            if finished:
                raise ReplayError(
                    f"{path} holds {finished} finished run(s): pass --resume to keep them, or "
                    "use another --out"
                )
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("")
            return
        for record in records:
            if "started" in record:
                key = (str(record["started"][0]), int(record["started"][1]))
                self.attempts[key] = self.attempts.get(key, 0) + 1
            else:
                self.done[(str(record["planner"]), int(record["seed"]))] = record

    def _read(self) -> list[dict[str, Any]]:
        text = self.path.read_text()
        lines = text.split("\n")
        records = []
        for number, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as exc:
                if number == len(lines) - 1:  # cut short by a crash: drop it, keep the rest
                    self.path.write_text("\n".join(lines[:-1]) + ("\n" if number else ""))
                    break
                raise ReplayError(f"{self.path}, line {number + 1}: not JSON ({exc})") from exc
        return records

    def check(self, items: int, shelf_life: int, calendar: Calendar = PAPER) -> None:
        """Refuse to resume runs made with another configuration."""
        ours = (items, shelf_life, asdict(calendar))
        for (planner, seed), row in self.done.items():
            parameters = row["parameters"]
            theirs = (row["items"], parameters["shelf_life"], parameters.get("calendar"))
            if theirs != ours:
                raise ReplayError(
                    f"{self.path} holds {planner} seed {seed} with items, shelf life, calendar "
                    f"= {theirs}, not {ours}: use another --out or drop --resume"
                )

    def start(self, planner: str, seed: int) -> int:
        """Mark an attempt; returns how many attempts came before it."""
        key = (planner, seed)
        before = self.attempts.get(key, 0)
        self.attempts[key] = before + 1
        self._append({"started": [planner, seed]})
        return before

    def finish(self, row: dict[str, Any]) -> None:
        self.done[(row["planner"], row["seed"])] = row
        self._append(row)

    def _append(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as handle:
            handle.write(json.dumps(record) + "\n")


def _post(client: httpx.Client, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    if response.status_code >= 400:
        raise ReplayError(f"{path}: HTTP {response.status_code} {response.text[:300]}")
    out: dict[str, Any] = response.json()
    return out


def _call(client: httpx.Client, path: str, body: dict[str, Any], where: str) -> dict[str, Any]:
    """``_post``, with the planner, seed, item and day of the request in any failure."""
    try:
        return _post(client, path, body)
    except ReplayError as exc:
        raise ReplayError(f"{where}: {exc}") from exc
    except httpx.HTTPError as exc:
        raise ReplayError(f"{where}: {path}: {type(exc).__name__}: {exc}") from exc


def replay_planner(
    url: str,
    panel: SalesPanel,
    planner: str,
    seed: int,
    shelf_life: int,
    run: str,
    concurrency: int,
    progress: Progress | None = None,
    attempt: int = 0,
    calendar: Calendar = PAPER,
) -> dict[str, Any]:
    """One planner and seed over the test period; a failure names the item and the day."""
    prefix = f"{run}-{planner}-s{seed}-a{attempt}"
    where = f"{planner} seed {seed}"
    days = np.flatnonzero(calendar.test_days(panel.dates))
    n_items = len(panel.items)
    inventory = np.zeros((n_items, shelf_life))
    store = np.random.default_rng(seed)
    totals = {"shipped": 0.0, "wasted": 0.0, "stockouts": 0.0, "demand": 0.0}
    trace: dict[str, list[Any]] = {"orders": [], "mean": [], "std": [], "inventory": []}
    task = progress.add_task(f"{planner} seed {seed}", total=days.size) if progress else None
    started = time.perf_counter()
    latencies: list[float] = []
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    with (
        httpx.Client(base_url=url, timeout=120, limits=limits) as client,
        ThreadPoolExecutor(max_workers=concurrency) as pool,
    ):
        for day in days:
            date = str(panel.dates[day].date())

            def ask(
                i: int, day: int = day, date: str = date, state: np.ndarray = inventory
            ) -> dict[str, Any]:
                t0 = time.perf_counter()
                out = _call(
                    client,
                    "/order",
                    {
                        "item": str(panel.items[i]),
                        "date": date,
                        "planner": planner,
                        "inventory": state[i].tolist(),
                        "history": panel.demand[day - HISTORY_DAYS : day, i].tolist(),
                        "event_id": f"{prefix}-{panel.items[i]}-{date}",
                    },
                    f"{where}, item {panel.items[i]}, day {date}",
                )
                latencies.append(time.perf_counter() - t0)
                return out

            answers = list(pool.map(ask, range(n_items)))
            orders = np.array([a["order_quantity"] for a in answers], dtype=np.float64)
            demand = np.round(panel.demand[day])
            trace["inventory"].append(inventory.sum(axis=1).tolist())
            out = step(inventory, orders, demand, store)
            for i, answer in enumerate(answers):
                _call(
                    client,
                    "/webhooks/sales",
                    {
                        "event_id": answer["event_id"],
                        "demand": float(demand[i]),
                        "sales": float(out.sales[i]),
                        "waste": float(out.waste[i]),
                        "stockouts": float(out.stockouts[i]),
                    },
                    f"{where}, item {panel.items[i]}, day {date}",
                )
            inventory = out.inventory
            totals["shipped"] += float(orders.sum())
            totals["wasted"] += float(out.waste.sum())
            totals["stockouts"] += float(out.stockouts.sum())
            totals["demand"] += float(demand.sum())
            trace["orders"].append(orders.tolist())
            # the network's Gaussian (before censoring at 0): the PIT of reliability.png and
            # the band of orders.png
            trace["mean"].append([a["expected"]["demand_loc"][0] for a in answers])
            trace["std"].append([a["expected"]["demand_scale"][0] for a in answers])
            if progress is not None and task is not None:
                progress.advance(task)
    seconds = time.perf_counter() - started
    lat = np.array(latencies) * 1e3
    return {
        "planner": planner,
        "seed": seed,
        "items": n_items,
        "days": int(days.size),
        "metrics": {
            **totals,
            "reward": -(totals["wasted"] + totals["stockouts"]),
            "waste_percent": 100 * totals["wasted"] / max(totals["shipped"], 1.0),
            "stockout_percent": 100 * totals["stockouts"] / max(totals["demand"], 1.0),
            "order_p50_ms": float(np.percentile(lat, 50)),
            "order_p99_ms": float(np.percentile(lat, 99)),
        },
        "parameters": {
            "shelf_life": shelf_life,
            "concurrency": concurrency,
            "url": url,
            "event_prefix": f"{prefix}-",
            "calendar": asdict(calendar),
        },
        "wall_seconds": seconds,
        "version": __version__,
        "trace": trace,
    }


def _calendar(rows: list[dict[str, Any]]) -> Calendar:
    """The calendar the rows were replayed on (the paper's for rows made before it was kept)."""
    stored = rows[0]["parameters"].get("calendar") if rows else None
    return Calendar(**stored) if isinstance(stored, dict) else PAPER


def markdown(rows: list[dict[str, Any]]) -> str:
    planners = [
        p
        for p in ("calibrated", "uncalibrated", "heuristic")
        if any(r["planner"] == p for r in rows)
    ]
    seeds = sorted({r["seed"] for r in rows})
    items = rows[0]["items"] if rows else 0
    calendar = _calendar(rows)

    def cell(planner: str, key: str, digits: int = 0) -> str:
        values = [r["metrics"][key] for r in rows if r["planner"] == planner]
        mean = float(np.mean(values))
        spread = f" ± {np.std(values, ddof=1):,.{digits}f}" if len(values) > 1 else ""
        return f"{mean:,.{digits}f}{spread}"

    lines = [
        f"Units over {items} items and the test period ({calendar.test_start}.."
        f"{calendar.test_end}), mean ± std "
        f"over {len(seeds)} seeds, through the HTTP API.",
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
        ("/order p50 ms", "order_p50_ms", 1),
        ("/order p99 ms", "order_p99_ms", 1),
    ):
        lines.append(f"| {label} | " + " | ".join(cell(p, key, digits) for p in planners) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], panel: SalesPanel, out: Path, n_items: int = 4) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    days = panel.dates[_calendar(rows).test_days(panel.dates)]
    runs = {r["planner"]: r for r in rows if r["seed"] == min(x["seed"] for x in rows)}
    shown = min(n_items, len(panel.items))
    fig, axes = plt.subplots(shown, 1, figsize=(11, 2.8 * shown), squeeze=False)
    demand_rows = np.flatnonzero(panel.dates.isin(days))
    for k in range(shown):
        ax = axes[k, 0]
        ax.plot(days, panel.demand[demand_rows, k], color="black", label="demand (sales)")
        for planner, run in runs.items():
            orders = np.array(run["trace"]["orders"])[:, k]
            line = ax.step(days, orders, where="post", label=f"{planner}: order")[0]
            stock = np.array(run["trace"]["inventory"])[:, k]
            ax.plot(
                days,
                stock,
                linestyle=":",
                color=line.get_color(),
                label=f"{planner}: stock at the start of the day",
            )
        if "calibrated" in runs:
            mean = np.array(runs["calibrated"]["trace"]["mean"])[:, k]
            std = np.array(runs["calibrated"]["trace"]["std"])[:, k]
            ax.fill_between(
                days,
                mean - 1.645 * std,
                mean + 1.645 * std,
                alpha=0.2,
                label="raw forecast, 90% (MC dropout)",
            )
        ax.set_title(f"item {panel.items[k]}")
    axes[0, 0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(out / "orders.png", dpi=100)
    plt.close(fig)
    return "orders.png"


def reliability(
    rows: list[dict[str, Any]], panel: SalesPanel, out: Path, recalibrator: Any
) -> str | None:
    """Reliability of the day-ahead-1 demand forecasts the calibrated runs were given: raw
    MC-dropout Gaussians, and after the artifact's recalibrator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from models.calibration.metrics import calibration_error, gaussian_pit, reliability_curve

    runs = [r for r in rows if r["planner"] == "calibrated" and "trace" in r]
    if not runs:
        return None
    days = np.flatnonzero(_calendar(rows).test_days(panel.dates))
    demand = np.round(panel.demand[days]).ravel()
    mean = np.array(runs[0]["trace"]["mean"]).ravel()
    std = np.array(runs[0]["trace"]["std"]).ravel()
    raw = gaussian_pit(mean, std, demand)
    fig, ax = plt.subplots(figsize=(5, 4.5))
    ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
    curves = [("raw MC dropout", raw)]
    if recalibrator is not None:
        curves.append(("recalibrated", recalibrator.transform(raw)))
    for label, pit in curves:
        levels, observed = reliability_curve(pit)
        ax.plot(
            levels,
            observed,
            marker="o",
            markersize=3,
            label=f"{label} (eq. 2: {calibration_error(pit):.3f})",
        )
    ax.set_xlabel("expected quantile p")
    ax.set_ylabel("observed frequency")
    ax.set_title("demand forecast for the day, test period")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=110)
    plt.close(fig)
    return "reliability.png"


def write(
    rows: list[dict[str, Any]],
    panel: SalesPanel,
    out: Path,
    console: Console,
    recalibrator: Any = None,
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    slim = [{k: v for k, v in r.items() if k != "trace" or r["seed"] == 0} for r in rows]
    (out / "results.json").write_text(json.dumps(slim, indent=1))
    (out / "results.md").write_text(markdown(rows))
    made = [plot(rows, panel, out), reliability(rows, panel, out, recalibrator)]
    console.print(markdown(rows))
    files = ", ".join(str(out / m) for m in ("results.json", "results.md", *made) if m)
    console.print(f"wrote {files}")


def progress_bar(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )
