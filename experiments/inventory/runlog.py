"""``OUT/runs.jsonl``: the inventory replay's finished runs, kept as they finish."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from caldec.models.datasets.favorita import PAPER, Calendar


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
        path.parent.mkdir(parents=True, exist_ok=True)  # --resume of a run never started too
        records = self._read() if path.is_file() else []
        finished = sum(1 for r in records if "started" not in r)
        if not resume:
            if finished:
                raise ReplayError(
                    f"{path} holds {finished} finished run(s): pass --resume to keep them, or "
                    "use another --out"
                )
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

    def check(
        self, items: int, rules: dict[str, Any], calendar: Calendar = PAPER, refit_every: int = 0
    ) -> None:
        """Refuse to resume runs made with another configuration."""
        ours = (items, rules, asdict(calendar), refit_every)
        for (planner, seed), row in self.done.items():
            parameters = row["parameters"]
            stored = parameters.get("rules") or {"shelf_life": parameters.get("shelf_life")}
            theirs = (
                row["items"],
                stored,
                parameters.get("calendar"),
                parameters.get("refit_every", 0),
            )
            if theirs != ours:
                raise ReplayError(
                    f"{self.path} holds {planner} seed {seed} with items, rules, calendar, "
                    f"refits = {theirs}, not {ours}: use another --out or drop --resume"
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
