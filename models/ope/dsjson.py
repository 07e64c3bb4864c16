"""Vowpal Wabbit's dsjson (``vw --dsjson``'s CB ADF lines) as a ``LogStream``.

Shared features become the context (numbers as they are, strings one-hot); actions are the
``_label_Action`` ids (1-based), ``K`` the largest id seen; with per-action features (beyond the
action's name) the contexts are per action. The columns are known only once every line has been
seen, so the scan reads the whole file once (keeping only the feature names, in order of first
appearance) and the chunks read it again.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple, cast

import numpy as np
import orjson

from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import (
    MAX_ACTIONS,
    BanditLog,
    LogChunk,
    LogShape,
    LogStream,
    default_event_id,
)
from caldec.models.types import FloatArray


def open_lines(path: Path) -> IO[bytes]:
    if path.suffix == ".gz":
        return cast(IO[bytes], gzip.open(path, "rb"))
    return path.open("rb")


def json_lines(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """``(line number, object)`` of each non-blank line; anything else is a one-line error."""
    with open_lines(path) as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                value = orjson.loads(line)
            except orjson.JSONDecodeError as exc:
                raise ModelInputError(f"{path.name} line {number}: not JSON ({exc.msg})") from exc
            if not isinstance(value, dict):
                raise ModelInputError(f"{path.name} line {number}: not a JSON object")
            yield number, value


def number(value: Any, what: str, where: str) -> float:
    kind = type(value)  # (not isinstance: a bool is no number here; the hot path of a read)
    if kind is float:
        x: float = value
    elif kind is int:
        try:
            x = float(value)
        except OverflowError:
            x = math.inf
    else:
        raise ModelInputError(f"{where}: {what} must be a number")
    if not math.isfinite(x):
        raise ModelInputError(f"{where}: {what} must be finite")
    return x


class _Vocabulary:
    """Feature names to columns, in order of first appearance: numbers keep their value,
    a string ``v`` of feature ``k`` is the one-hot column ``k=v``."""

    def __init__(self) -> None:
        self.index: dict[str, int] = {}

    def pairs(self, features: dict[str, Any], where: str) -> Iterator[tuple[str, float]]:
        for name, value in _flatten(features):
            if isinstance(value, str):
                name, value = f"{name}={value}", 1.0
            yield name, number(value, f"feature {name!r}", where)

    def learn(self, features: dict[str, Any], where: str) -> None:
        for name, _ in self.pairs(features, where):
            self.index.setdefault(name, len(self.index))

    def fill(self, out: FloatArray, features: dict[str, Any], where: str) -> None:
        for name, x in self.pairs(features, where):
            j = self.index.get(name)
            if j is None:
                raise ModelInputError(f"{where}: feature {name!r} was not there when first read")
            out[j] = x


def _flatten(features: dict[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    for key, value in features.items():
        if key.startswith("_"):
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _flatten(value, f"{name}.")
        elif isinstance(value, list):
            for i, item in enumerate(value):
                yield f"{name}[{i}]", item
        else:
            yield name, value


class _Round(NamedTuple):
    chosen: int  # 0-based
    listed: list[int]  # the actions of 'a', 0-based, in the line's order
    reward: float
    pscore: float
    event_id: str
    context: dict[str, Any]
    per_action: dict[int, dict[str, Any]]  # action -> its own features (beyond its name)
    names: dict[int, str]  # action -> the name caldec's export gives it
    dist: list[float] | None  # 'p', in the order of 'a'


def _is_id(value: Any) -> bool:
    return type(value) is int and value >= 1


def _parse(line: dict[str, Any], path: Path, name: str, number_: int) -> _Round:
    where = f"{name} line {number_}"
    if "_label_cost" not in line or "_label_Action" not in line:
        raise ModelInputError(f"{where}: no _label_cost/_label_Action (an unlabelled round)")
    chosen = line["_label_Action"]
    action_ids = line.get("a") or [chosen]
    if not isinstance(action_ids, list) or not all(map(_is_id, action_ids)):
        raise ModelInputError(f"{where}: 'a' must list 1-based action ids")
    if len(set(action_ids)) != len(action_ids):
        twice = next(a for a in action_ids if action_ids.count(a) > 1)
        raise ModelInputError(f"{where}: 'a' lists action {twice} twice")
    if not _is_id(chosen) or chosen not in action_ids:
        raise ModelInputError(f"{where}: _label_Action must be one of 'a'")
    if max(action_ids) > MAX_ACTIONS:
        raise ModelInputError(f"{where}: action ids above {MAX_ACTIONS} are not supported")
    cost = number(line["_label_cost"], "_label_cost", where)
    prob = line.get("_label_probability")
    event = line.get("EventId")
    if event is None and "EventId" not in line:
        event = default_event_id(path.stem, number_)
    if not isinstance(event, str):
        raise ModelInputError(f"{where}: EventId must be a string, got {event!r}")
    context = line.get("c") or {}
    if not isinstance(context, dict):
        raise ModelInputError(f"{where}: 'c' must be an object")
    multi = context.get("_multi") or []
    if not isinstance(multi, list):
        raise ModelInputError(f"{where}: 'c._multi' must be a list")
    per_action: dict[int, dict[str, Any]] = {}
    names: dict[int, str] = {}
    for a, features in zip(action_ids, multi, strict=False):
        if isinstance(features, dict):
            per_action[a - 1] = {k: v for k, v in features.items() if k != "arm"}
            label = features.get("arm")  # caldec's export names each action here
            if isinstance(label, dict) and len(label) == 1:
                names[a - 1] = str(next(iter(label)))
    p = line.get("p")
    dist = None
    if p is not None:
        if not isinstance(p, list) or len(p) != len(action_ids):
            raise ModelInputError(f"{where}: 'p' must list one probability per action of 'a'")
        dist = [number(q, "each of 'p'", where) for q in p]
    return _Round(
        chosen=chosen - 1,
        listed=[a - 1 for a in action_ids],
        reward=-cost,
        pscore=np.nan if prob is None else number(prob, "_label_probability", where),
        event_id=event,
        context=context,
        per_action=per_action,
        names=names,
        dist=dist,
    )


class DsjsonStream(LogStream):
    """A dsjson file, read twice: the scan (columns, ``K``, rounds), then the chunks."""

    fmt = "dsjson"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._shared = _Vocabulary()
        self._action = _Vocabulary()
        self._full = True  # every round lists every action (no eligible sets to keep)
        self._with_dist = True  # every round has 'p'

    def _rounds(self) -> Iterator[tuple[int, _Round]]:
        path, name = self.path, self.name
        for line_number, line in json_lines(path):
            yield line_number, _parse(line, path, name, line_number)

    def _scan(self) -> LogShape:
        n_actions, rounds, fewest = 0, 0, MAX_ACTIONS + 1
        names_by_id: dict[int, str] = {}
        for line_number, r in self._rounds():
            where = f"{self.name} line {line_number}"
            rounds += 1
            n_actions = max(n_actions, max(r.listed) + 1)
            fewest = min(fewest, len(r.listed))
            self._with_dist = self._with_dist and r.dist is not None
            self._shared.learn(r.context, where)
            for a, own in r.per_action.items():
                self._action.learn(own, where)
                if a in r.names:
                    names_by_id.setdefault(a, r.names[a])
        self._full = fewest >= n_actions
        shared, action = list(self._shared.index), list(self._action.index)
        feature_names = [*shared, *action] if action else shared or ["bias"]
        known = [names_by_id.get(a) for a in range(n_actions)]
        action_names = (
            [str(a) for a in known] if None not in known and len(set(known)) == len(known) else None
        )
        return LogShape(
            rounds=rounds,
            n_actions=n_actions,
            n_features=len(feature_names),
            per_action=bool(action),
            action_names=action_names,
            feature_names=feature_names,
        )

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        batch: list[tuple[int, _Round]] = []
        start = 0
        for item in self._rounds():
            batch.append(item)
            if len(batch) == size:
                yield self._chunk(shape, batch, start)
                start += len(batch)
                batch = []
        if batch:
            yield self._chunk(shape, batch, start)

    def _chunk(self, shape: LogShape, batch: list[tuple[int, _Round]], start: int) -> LogChunk:
        n, k = len(batch), shape.n_actions
        d_shared, d_action = len(self._shared.index), len(self._action.index)
        shared = np.zeros((n, max(d_shared, 1)))
        per = np.zeros((n, k, d_action)) if d_action else None
        dist = np.zeros((n, k)) if self._with_dist else None
        for i, (line_number, r) in enumerate(batch):
            where = f"{self.name} line {line_number}"
            if max(r.listed) >= k:
                raise ModelInputError(f"{where}: action {max(r.listed) + 1} was not there before")
            self._shared.fill(shared[i], r.context, where)
            if per is not None:
                for a, own in r.per_action.items():
                    self._action.fill(per[i, a], own, where)
            if dist is not None:
                if r.dist is None:
                    raise ModelInputError(f"{where}: 'p' was not there when first read")
                dist[i, r.listed] = r.dist
        contexts: FloatArray
        if per is None:
            contexts = shared if d_shared else np.ones((n, 1))
        elif d_shared:
            contexts = np.concatenate([np.repeat(shared[:, None, :], k, axis=1), per], axis=2)
        else:
            contexts = per
        rounds = [r for _, r in batch]
        log = BanditLog(
            contexts=contexts,
            actions=np.array([r.chosen for r in rounds], dtype=np.int64),
            rewards=np.array([r.reward for r in rounds], dtype=np.float64),
            pscores=np.array([r.pscore for r in rounds], dtype=np.float64),
            n_actions=k,
            event_ids=[r.event_id for r in rounds],
            feature_names=shape.feature_names,
            action_names=shape.action_names,
            eligible=None if self._full else [sorted(r.listed) for r in rounds],
            action_dist=dist,
        )
        numbers = np.array([line_number for line_number, _ in batch], dtype=np.int64)
        return LogChunk(log, start, numbers, "line", self.name)
