"""``caldec replay inventory``: the test period, day by day, for every item, through the HTTP API.

The client plays the store. Each day it asks ``POST /orders`` once for every item (its shelf by
age, the orders on their way, the last 40 days of sales), plays the day with the historical
sales as demand on the exact simulator (random or FIFO issuing, seeded; an order arrives after
the lead time), and reports each item's outcome to ``POST /webhooks/sales`` (``concurrency`` at
a time). With ``refit_every`` it also asks ``POST /inventory/refit`` every that many days (a
refitting arm; the paper's arms never refit). Results: one row per planner and seed, written by
``experiments.inventory.report``.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from caldec import __version__
from caldec.experiments.inventory.runlog import ReplayError
from caldec.experiments.inventory.store import Store
from caldec.models.datasets.favorita import PAPER, Calendar, SalesPanel
from caldec.models.datasets.known_ahead import KnownAhead
from caldec.models.inventory.replenishment import PAPER_RULES, Replenishment

HISTORY_DAYS = 56  # 28 for the features, 28 more for the count model's level correction


def _post(client: httpx.Client, path: str, body: dict[str, Any]) -> dict[str, Any]:
    response = client.post(path, json=body)
    if response.status_code >= 400:
        raise ReplayError(f"{path}: HTTP {response.status_code} {response.text[:300]}")
    out: dict[str, Any] = response.json()
    return out


def _call(client: httpx.Client, path: str, body: dict[str, Any], where: str) -> dict[str, Any]:
    """``_post``, with the planner, seed, item(s) and day of the request in any failure."""
    try:
        return _post(client, path, body)
    except ReplayError as exc:
        raise ReplayError(f"{where}: {exc}") from exc
    except httpx.HTTPError as exc:
        raise ReplayError(f"{where}: {path}: {type(exc).__name__}: {exc}") from exc


def rules_body(rules: Replenishment) -> dict[str, Any]:
    """The request's ``parameters``: the rules that differ from the paper's (the shelf life
    always, so that the server's default cannot silently differ from the client's)."""
    paper = asdict(PAPER_RULES)
    body = {k: v for k, v in asdict(rules).items() if v != paper[k]}
    return {**body, "shelf_life": rules.shelf_life}


def _named(items: list[str]) -> str:
    return ",".join(items[:3]) + (f",... ({len(items)})" if len(items) > 3 else "")


def replay_planner(
    url: str,
    panel: SalesPanel,
    planner: str,
    seed: int,
    rules: Replenishment,
    run: str,
    concurrency: int,
    progress: Progress | None = None,
    attempt: int = 0,
    calendar: Calendar = PAPER,
    refit_every: int = 0,
    known: KnownAhead | None = None,
) -> dict[str, Any]:
    """One planner and seed over the test period; a failure names the day and the items. With
    ``known``, each item also sends what is known ahead: its promotions on the horizon's days and
    the 28 before, and its prices (a count-gbm model reads them; the paper's ignores them)."""
    prefix = f"{run}-{planner}-s{seed}-a{attempt}"
    where = f"{planner} seed {seed}"
    days = np.flatnonzero(calendar.test_days(panel.dates))
    names = [str(i) for i in panel.items]
    n_items = len(names)
    store = Store(n_items, rules, np.random.default_rng(seed))
    trace = store.trace
    trace.update({"loc": [], "scale": [], "size": []})
    task = progress.add_task(f"{planner} seed {seed}", total=days.size) if progress else None
    started = time.perf_counter()
    latencies: list[float] = []
    refits: list[dict[str, Any]] = []
    parameters = rules_body(rules)
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    with (
        httpx.Client(base_url=url, timeout=300, limits=limits) as client,
        ThreadPoolExecutor(max_workers=concurrency) as pool,
    ):
        for n, day in enumerate(days):
            date = str(panel.dates[day].date())
            if refit_every and n and n % refit_every == 0:
                refits.append(_refit(client, f"{where}, day {date}"))
            body = {
                "date": date,
                "planner": planner,
                "event_id": f"{prefix}-{date}",
                "parameters": parameters,
                "items": [
                    {
                        "item": names[i],
                        "inventory": store.inventory[i].tolist(),
                        "pipeline": store.pipeline[i].tolist(),
                        "history": panel.demand[max(day - HISTORY_DAYS, 0) : day, i].tolist(),
                        "event_id": f"{prefix}-{names[i]}-{date}",
                        **_known_ahead(known, day, i),
                    }
                    for i in range(n_items)
                ],
            }
            t0 = time.perf_counter()
            answers = _call(client, "/orders", body, f"{where}, items {_named(names)}, day {date}")
            latencies.append(time.perf_counter() - t0)
            placed = answers["orders"]
            orders = np.array([a["order_quantity"] for a in placed], dtype=np.float64)
            demand = np.round(panel.demand[day])
            out = store.play(orders, demand)

            def report(
                i: int, date: str = date, out: Any = out, demand: Any = demand,
                placed: list[dict[str, Any]] = placed,
            ) -> None:  # fmt: skip
                _call(
                    client,
                    "/webhooks/sales",
                    {
                        "event_id": placed[i]["event_id"],
                        "demand": float(demand[i]),
                        "sales": float(out.sales[i]),
                        "waste": float(out.waste[i]),
                        "stockouts": float(out.stockouts[i]),
                    },
                    f"{where}, item {names[i]}, day {date}",
                )

            list(pool.map(report, range(n_items)))
            # the network's Gaussian per day ahead (before censoring at 0): the PITs of the
            # calibration report and the band of orders.png
            trace["loc"].append([a["expected"]["demand_loc"] for a in placed])
            trace["scale"].append([a["expected"]["demand_scale"] for a in placed])
            if all("demand_size" in a["expected"] for a in placed):  # a count-gbm model's
                trace["size"].append([a["expected"]["demand_size"] for a in placed])
            if progress is not None and task is not None:
                progress.advance(task)
    seconds = time.perf_counter() - started
    lat = np.array(latencies) * 1e3
    return {
        "planner": planner + ("-refit" if refit_every else ""),
        "seed": seed,
        "items": n_items,
        "days": int(days.size),
        "metrics": {
            **store.metrics(),
            "orders_p50_ms": float(np.percentile(lat, 50)),
            "orders_p99_ms": float(np.percentile(lat, 99)),
        },
        "parameters": {
            "rules": asdict(rules),
            "shelf_life": rules.shelf_life,
            "concurrency": concurrency,
            "url": url,
            "event_prefix": f"{prefix}-",
            "calendar": asdict(calendar),
            "refit_every": refit_every,
            "refits": refits,
        },
        "wall_seconds": seconds,
        "version": __version__,
        "trace": trace,
    }


HORIZON = 5  # the days ahead a request's promotions and prices cover (the planner's horizon)


def _known_ahead(known: KnownAhead | None, day: int, i: int) -> dict[str, Any]:
    """Item ``i``'s known-ahead fields of an order on panel day ``day`` (days past the panel's
    end repeat its last day)."""
    if known is None:
        return {}
    last = known.promo.shape[0] - 1
    ahead = np.minimum(day + np.arange(HORIZON), last)
    out: dict[str, Any] = {
        "promotion": known.promo[ahead, i].tolist(),
        "promotion_history": known.promo[max(day - HISTORY_DAYS, 0) : day, i].tolist(),
    }
    if known.price is not None:
        if np.all(np.isfinite(known.price[ahead, i])):
            out["price"] = known.price[ahead, i].tolist()
        past = known.price[max(day - HISTORY_DAYS, 0) : day, i]
        out["price_history"] = [float(v) if np.isfinite(v) else None for v in past]
    return out


def _refit(client: httpx.Client, where: str) -> dict[str, Any]:
    """``POST /inventory/refit``; a refusal (409: too few points, or not better) is recorded."""
    try:
        response = client.post("/inventory/refit")
    except httpx.HTTPError as exc:
        raise ReplayError(f"{where}: /inventory/refit: {type(exc).__name__}: {exc}") from exc
    if response.status_code not in (200, 409):
        raise ReplayError(f"{where}: /inventory/refit: HTTP {response.status_code}")
    body: dict[str, Any] = response.json()
    keep = ("accepted", "model_version", "calibration_error_before", "calibration_error_after")
    summary = {k: body.get(k) for k in keep if k in body}
    return {"status": response.status_code, **summary, "detail": body.get("detail")}


def progress_bar(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )
