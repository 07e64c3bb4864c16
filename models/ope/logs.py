"""Logged bandit feedback read from the files other tools write: Vowpal Wabbit's dsjson, Open
Bandit Pipeline's arrays (``.npz``/``.parquet``, or the JSON lines ``caldec export`` and
``GET /policies/{name}/log?format=obp`` write), and the Open Bandit Dataset's CSV files
(``models.ope.obd``).

Every reader returns a ``BanditLog``: one row per round, in log order. Missing propensities are
NaN (``BanditLog.feedback`` refuses them, ``usable`` drops them with a count), never invented.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from caldec.models.errors import ModelInputError
from caldec.models.ope.estimators import LoggedFeedback
from caldec.models.types import FloatArray

LOG_FORMATS = ("dsjson", "obp", "obd")
MAX_ACTIONS = 100_000


@dataclass(frozen=True)
class BanditLog:
    """Rounds of logged feedback. ``contexts`` is ``(n, d)`` (shared) or ``(n, K, d)``;
    ``pscores`` may hold NaN (unknown); ``action_dist`` is the logging policy's whole
    distribution where the log kept it; ``positions`` are 0-based slots (OBD has 3)."""

    contexts: FloatArray
    actions: NDArray[np.int64]
    rewards: FloatArray
    pscores: FloatArray
    n_actions: int
    event_ids: list[str]
    positions: NDArray[np.int64] | None = None
    action_names: list[str] | None = None
    feature_names: list[str] | None = None
    eligible: list[list[int] | None] | None = None
    action_dist: FloatArray | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.actions.shape[0])

    def feedback(self) -> LoggedFeedback:
        """The checked ``LoggedFeedback``; raises when any propensity is missing."""
        missing = int(np.count_nonzero(~np.isfinite(self.pscores)))
        if missing:
            raise ModelInputError(
                f"{missing} of {self.n} rounds have no logged propensity: inverse-propensity "
                "estimates need the probability of every logged action (use usable() to drop them)"
            )
        return LoggedFeedback.of(self.actions, self.rewards, self.pscores, self.n_actions)

    def usable(self) -> BanditLog:
        """The rounds with a logged propensity (a note says how many were dropped)."""
        keep = np.isfinite(self.pscores)
        dropped = int((~keep).sum())
        if dropped == 0:
            return self
        if dropped == self.n:
            raise ModelInputError(
                "no round of this log has a logged propensity: it cannot be evaluated off-policy "
                "(decisions logged before caldec recorded probabilities, or a log without them)"
            )
        return self.subset(
            np.flatnonzero(keep),
            note=f"{dropped} of {self.n} rounds have no logged propensity and were left out",
        )

    def subset(self, rows: NDArray[np.int64], note: str | None = None) -> BanditLog:
        pick = [int(i) for i in rows]
        return replace(
            self,
            contexts=self.contexts[rows],
            actions=self.actions[rows],
            rewards=self.rewards[rows],
            pscores=self.pscores[rows],
            event_ids=[self.event_ids[i] for i in pick],
            positions=None if self.positions is None else self.positions[rows],
            eligible=None if self.eligible is None else [self.eligible[i] for i in pick],
            action_dist=None if self.action_dist is None else self.action_dist[rows],
            notes=[*self.notes, *([note] if note else [])],
        )

    def check(self) -> BanditLog:
        n = self.n
        if n == 0:
            raise ModelInputError("the log has no rounds")
        if (
            self.contexts.shape[0] != n
            or self.rewards.shape != (n,)
            or self.pscores.shape != (n,)
            or len(self.event_ids) != n
        ):
            raise ModelInputError("every round needs a context, an action, a reward and an id")
        if not np.all(np.isfinite(self.contexts)):
            raise ModelInputError("contexts must contain only finite values")
        if not np.all(np.isfinite(self.rewards)):
            raise ModelInputError("rewards must be finite")
        if np.any((self.actions < 0) | (self.actions >= self.n_actions)):
            raise ModelInputError(f"actions must lie in [0, {self.n_actions})")
        known = np.isfinite(self.pscores)
        if np.any((self.pscores[known] <= 0) | (self.pscores[known] > 1)):
            raise ModelInputError("logged propensities must lie in (0, 1]")
        return self


def _open(path: Path) -> IO[str]:
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    return path.open(encoding="utf-8")


def _json_lines(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    with _open(path) as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                value = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ModelInputError(f"{path.name} line {number}: not JSON ({exc.msg})") from exc
            if not isinstance(value, dict):
                raise ModelInputError(f"{path.name} line {number}: not a JSON object")
            yield number, value


def _number(value: Any, what: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ModelInputError(f"{where}: {what} must be a number")
    x = float(value)
    if not np.isfinite(x):
        raise ModelInputError(f"{where}: {what} must be finite")
    return x


class _Vocabulary:
    """Feature names to columns, in order of first appearance: numbers keep their value,
    a string ``v`` of feature ``k`` is the one-hot column ``k=v``."""

    def __init__(self) -> None:
        self.index: dict[str, int] = {}

    def row(self, features: dict[str, Any], where: str) -> dict[int, float]:
        out: dict[int, float] = {}
        for name, value in _flatten(features):
            if isinstance(value, str):
                name, value = f"{name}={value}", 1.0
            x = _number(value, f"feature {name!r}", where)
            out[self.index.setdefault(name, len(self.index))] = x
        return out

    def dense(self, rows: list[dict[int, float]]) -> FloatArray:
        out = np.zeros((len(rows), max(len(self.index), 1)))
        for i, row in enumerate(rows):
            for j, x in row.items():
                out[i, j] = x
        return out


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


def read_dsjson(path: Path) -> BanditLog:
    """A dsjson file (``vw --dsjson``'s CB ADF lines): shared features become the context
    (numbers as they are, strings one-hot); actions are the ``_label_Action`` ids (1-based),
    ``K`` the largest id seen; with per-action features (beyond the action's name) the
    contexts are per action."""
    shared_vocab, action_vocab = _Vocabulary(), _Vocabulary()
    shared_rows: list[dict[int, float]] = []
    action_rows: list[dict[int, dict[int, float]]] = []
    actions, rewards, pscores, events = [], [], [], []
    eligible: list[list[int] | None] = []
    dists: list[dict[int, float] | None] = []
    names_by_id: dict[int, str] = {}
    n_actions = 0
    for number, line in _json_lines(path):
        where = f"{path.name} line {number}"
        if "_label_cost" not in line or "_label_Action" not in line:
            raise ModelInputError(f"{where}: no _label_cost/_label_Action (an unlabelled round)")
        action_ids = line.get("a") or [line["_label_Action"]]
        if not all(isinstance(a, int) and a >= 1 for a in action_ids):
            raise ModelInputError(f"{where}: 'a' must list 1-based action ids")
        chosen = line["_label_Action"]
        if not isinstance(chosen, int) or chosen not in action_ids:
            raise ModelInputError(f"{where}: _label_Action must be one of 'a'")
        if max(action_ids) > MAX_ACTIONS:
            raise ModelInputError(f"{where}: action ids above {MAX_ACTIONS} are not supported")
        n_actions = max(n_actions, *action_ids)
        cost = _number(line["_label_cost"], "_label_cost", where)
        prob = line.get("_label_probability")
        pscores.append(np.nan if prob is None else _number(prob, "_label_probability", where))
        actions.append(chosen - 1)
        rewards.append(-cost)
        events.append(str(line.get("EventId", f"{path.stem}:{number}")))
        context = line.get("c") or {}
        if not isinstance(context, dict):
            raise ModelInputError(f"{where}: 'c' must be an object")
        shared_rows.append(shared_vocab.row(context, where))
        multi = context.get("_multi") or []
        per_action: dict[int, dict[int, float]] = {}
        for a, features in zip(action_ids, multi, strict=False):
            if isinstance(features, dict):
                own = {k: v for k, v in features.items() if k != "arm"}
                per_action[a - 1] = action_vocab.row(own, where)
                label = features.get("arm")  # caldec's export names each action here
                if isinstance(label, dict) and len(label) == 1:
                    names_by_id.setdefault(a - 1, next(iter(label)))
        action_rows.append(per_action)
        eligible.append(sorted(a - 1 for a in action_ids))
        p = line.get("p")
        if isinstance(p, list) and len(p) == len(action_ids):
            pairs = zip(action_ids, p, strict=True)
            dists.append({a - 1: _number(q, "p", where) for a, q in pairs})
        else:
            dists.append(None)
    if not actions:
        raise ModelInputError(f"{path.name} holds no rounds")
    shared = shared_vocab.dense(shared_rows) if shared_vocab.index else None
    if action_vocab.index:  # per-action contexts: (n, K, d_shared + d_action)
        d_a = len(action_vocab.index)
        per = np.zeros((len(actions), n_actions, d_a))
        for i, row in enumerate(action_rows):
            for a, feats in row.items():
                for j, x in feats.items():
                    per[i, a, j] = x
        contexts = (
            per
            if shared is None
            else np.concatenate([np.repeat(shared[:, None, :], n_actions, axis=1), per], axis=2)
        )
        names = [*(shared_vocab.index if shared is not None else []), *action_vocab.index]
    else:
        contexts = shared if shared is not None else np.ones((len(actions), 1))
        names = list(shared_vocab.index) or ["bias"]
    dist = None
    if all(d is not None for d in dists):
        dist = np.zeros((len(actions), n_actions))
        for i, d in enumerate(dists):
            for a, q in (d or {}).items():
                dist[i, a] = q
    full = all(len(e or ()) == n_actions for e in eligible)
    known = [names_by_id.get(a) for a in range(n_actions)]
    action_names = (
        [str(a) for a in known] if None not in known and len(set(known)) == len(known) else None
    )
    return BanditLog(
        contexts=contexts,
        actions=np.array(actions, dtype=np.int64),
        rewards=np.array(rewards, dtype=np.float64),
        pscores=np.array(pscores, dtype=np.float64),
        n_actions=n_actions,
        event_ids=events,
        feature_names=names,
        action_names=action_names,
        eligible=None if full else eligible,
        action_dist=dist,
    ).check()


def _obp_arrays(arrays: dict[str, Any], name: str) -> BanditLog:
    missing = [k for k in ("action", "reward", "context") if k not in arrays]
    if missing:
        raise ModelInputError(f"{name}: OBP feedback needs {', '.join(missing)}")
    actions = np.asarray(arrays["action"])
    if not np.issubdtype(actions.dtype, np.integer):
        raise ModelInputError(f"{name}: 'action' must hold integer indices")
    n = actions.shape[0]
    pscore = arrays.get("pscore")
    pscores = np.full(n, np.nan) if pscore is None else np.asarray(pscore, dtype=np.float64)
    n_actions = int(arrays["n_actions"]) if "n_actions" in arrays else int(actions.max()) + 1
    events = arrays.get("event_id")
    positions = arrays.get("position")
    dist = arrays.get("action_dist")
    eligible = arrays.get("eligible")
    for key in ("reward", "pscore", "position"):
        if key in arrays and np.asarray(arrays[key]).shape[0] != n:
            raise ModelInputError(f"{name}: '{key}' has {np.asarray(arrays[key]).shape[0]} rows, "
                                  f"'action' has {n}")  # fmt: skip
    context = np.asarray(arrays["context"], dtype=np.float64)
    if context.shape[0] != n:
        raise ModelInputError(f"{name}: 'context' has {context.shape[0]} rows, 'action' has {n}")
    return BanditLog(
        contexts=context.reshape(n, -1),
        actions=actions.astype(np.int64),
        rewards=np.asarray(arrays["reward"], dtype=np.float64),
        pscores=pscores,
        n_actions=n_actions,
        event_ids=[f"{name}:{i}" for i in range(n)] if events is None else [str(e) for e in events],
        positions=None if positions is None else np.asarray(positions, dtype=np.int64),
        action_dist=None if dist is None else np.asarray(dist, dtype=np.float64),
        eligible=eligible,
    ).check()


def read_obp(path: Path) -> BanditLog:
    """OBP bandit feedback: ``.npz`` (the arrays of ``obp``'s ``bandit_feedback`` dict),
    ``.parquet`` (one row per round) or JSON lines (one object per round)."""
    suffix = "".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return _obp_arrays({k: data[k] for k in data.files}, path.name)
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path).to_pydict()
        return _obp_arrays(_columns(table, path.name), path.name)
    records: dict[str, list[Any]] = {}
    for number, line in _json_lines(path):
        for key in ("action", "reward", "context"):
            if key not in line:
                raise ModelInputError(f"{path.name} line {number}: no {key!r}")
        for key, value in line.items():
            records.setdefault(key, []).append(value)
    if not records:
        raise ModelInputError(f"{path.name} holds no rounds")
    return _obp_arrays(_columns(records, path.name), path.name)


def _columns(table: dict[str, list[Any]], name: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, values in table.items():
        if key == "timestamp":
            continue
        if key == "eligible":
            if any(v is not None for v in values):
                out[key] = [None if v is None else [int(a) for a in v] for v in values]
            continue
        if key == "pscore":
            out[key] = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        elif key == "action_dist":
            if any(v is None for v in values):
                continue
            out[key] = np.array(values, dtype=np.float64)
        elif key == "event_id":
            out[key] = [str(v) for v in values]
        else:
            try:
                out[key] = np.array(values)
            except ValueError as exc:
                raise ModelInputError(f"{name}: column {key!r} is ragged") from exc
            if out[key].dtype == object:
                raise ModelInputError(f"{name}: column {key!r} is not numeric")
    return out


def read_log(path: Path, fmt: str) -> BanditLog:
    """The log at ``path`` in ``fmt`` (``dsjson``, ``obp`` or ``obd``)."""
    if fmt not in LOG_FORMATS:
        raise ModelInputError(f"unknown log format {fmt!r} (one of {', '.join(LOG_FORMATS)})")
    if not path.is_file():
        raise ModelInputError(f"no log file at {path}")
    from caldec.models.ope.obd import read_obd  # (it imports this module)

    reader = {"dsjson": read_dsjson, "obp": read_obp, "obd": read_obd}[fmt]
    try:
        return reader(path)
    except ModelInputError:
        raise
    except (TypeError, ValueError, KeyError, IndexError, OverflowError, RecursionError,
            MemoryError, OSError, EOFError) as exc:  # fmt: skip
        raise ModelInputError(
            f"{path.name} is not a readable {fmt} log ({type(exc).__name__}: {str(exc)[:200]})"
        ) from exc
