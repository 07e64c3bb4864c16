"""``caldec replay bandit``: the benchmark's stream through the live HTTP API.

Every round is ``POST /choose-arm`` (with the round's event id), then ``POST /webhooks/reward``
with the chosen arm's reward. With ``concurrency=1`` the server sees the stream in order and, for
the same seed, makes exactly the in-process run's decisions (CalLinUCB policies are created with
``refit_mode="inline"`` so refits happen at the same rewards); the replay checks that itself.
With more concurrency rounds interleave and decisions may differ.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from caldec import __version__
from caldec.experiments.bandits.caldec_runner import run_caldec
from caldec.experiments.bandits.policies import PolicySpec, caldec_policy_body
from caldec.experiments.bandits.trace import Trace, event_id, metrics
from caldec.models.datasets.bandit_tasks import BanditTask


class ReplayError(RuntimeError):
    pass


def _check(response: httpx.Response, what: str) -> dict[str, Any]:
    if response.status_code >= 400:
        raise ReplayError(f"{what}: HTTP {response.status_code} {response.text[:300]}")
    body: dict[str, Any] = response.json()
    return body


def _refit_versions(client: httpx.Client, name: str) -> int:
    """The refits the server stored for the policy (each accepted refit is a version)."""
    count, after = 0, 0
    while True:
        response = client.get(f"/policies/{name}/versions", params={"after": after})
        page = response.json() if response.status_code == 200 else []
        count += sum(1 for v in page if v.get("reason") == "refit")
        cursor = response.headers.get("X-Next-Cursor")
        if not page or cursor is None:
            return count
        after = int(cursor)


def replay(
    url: str,
    task: BanditTask,
    spec: PolicySpec,
    seed: int,
    name: str,
    concurrency: int = 1,
    console: Console | None = None,
    event_prefix: str | None = None,
) -> dict[str, Any]:
    """Replay ``task`` through the API at ``url``; returns the HTTP and in-process metrics.

    Event ids are ``{event_prefix or name}:{round}``; the in-process run it is compared with
    uses the same ones (``caldec bench bandit`` uses ``{dataset}-s{seed}``: pass that prefix to
    a server that has not seen it to reproduce the benchmark's run exactly).
    """
    prefix = event_prefix or name
    if not spec.is_caldec:
        raise ReplayError(f"{spec.name} is a peer library policy; only caldec policies are served")
    console = console or Console()
    chosen = np.full(task.n_rounds, -1, dtype=np.int64)
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    with httpx.Client(base_url=url, timeout=60, limits=limits) as client:
        response = client.post(
            "/policies", json=caldec_policy_body(spec, name, task.arms, task.n_features, seed)
        )
        if response.status_code == 409:
            raise ReplayError(f"policy {name!r} already exists on {url}; pass another --name")
        _check(response, "create policy")
        index = {arm: i for i, arm in enumerate(task.arms)}

        def play(t: int) -> None:
            event = event_id(prefix, t)
            answer = client.post(
                "/choose-arm",
                json={"policy": name, "context": task.contexts[t].tolist(), "event_id": event},
            )
            if answer.status_code == 409:
                raise ReplayError(
                    f"event id {event!r} was already used by policy {name!r} on {url}; pass "
                    "another --event-prefix"
                )
            decision = _check(answer, f"choose-arm round {t}")
            arm = index[decision["arm"]]
            chosen[t] = arm
            _check(
                client.post(
                    "/webhooks/reward",
                    json={
                        "event_id": event,
                        "policy": name,
                        "reward": float(task.rewards[t, arm]),
                    },
                ),
                f"reward round {t}",
            )

        columns = (
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
        )
        start = time.perf_counter()
        with Progress(*columns, console=console) as progress:
            bar = progress.add_task(f"replay {task.name} via {url}", total=task.n_rounds)
            if concurrency == 1:
                for t in range(task.n_rounds):
                    play(t)
                    progress.advance(bar)
            else:
                lock = threading.Lock()

                def play_and_count(t: int) -> None:
                    play(t)
                    with lock:
                        progress.advance(bar)

                with ThreadPoolExecutor(max_workers=concurrency) as pool:
                    list(pool.map(play_and_count, range(task.n_rounds)))
        seconds = time.perf_counter() - start
        server = _check(client.get(f"/policies/{name}"), "read policy")
        refits = _refit_versions(client, name)
    http = metrics(task, Trace(chosen=chosen, seconds=seconds, n_refits=refits))
    local_trace = run_caldec(task, spec, seed, name, event_prefix=prefix)
    local = metrics(task, local_trace)
    same = bool(np.array_equal(local_trace.chosen, chosen))
    return {
        "dataset": task.name,
        "policy": spec.name,
        "seed": seed,
        "name": name,
        "url": url,
        "concurrency": concurrency,
        "event_prefix": prefix,
        "metrics": {**http, "rounds_per_second": task.n_rounds / seconds},
        "in_process": local,
        "matches_in_process": same,
        "server": {"model_version": server["model_version"], "counts": server["counts"]},
        "parameters": {"horizon": task.n_rounds, **spec.params},
        "wall_seconds": seconds,
        "version": __version__,
    }
