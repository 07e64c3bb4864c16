"""Logged bandit feedback read from the files other tools write: Vowpal Wabbit's dsjson
(``models.ope.dsjson``), Open Bandit Pipeline's arrays (``.npz``/``.parquet``, or the JSON lines
``caldec export`` and ``GET /policies/{name}/log?format=obp`` write: ``models.ope.obp``), and
the Open Bandit Dataset's CSV files (``models.ope.obd``).

Every reader is a ``LogStream``: its ``shape`` (actions, features, rounds: one scan of the file
in constant memory) and its ``chunks`` (the rounds in log order, a few thousand at a time, each
checked by ``models.ope.log_checks`` with the line or row of the file named in any refusal).
``read()`` gathers the chunks into one ``BanditLog`` for off-policy evaluation; ``caldec import``
consumes the chunks, so its memory does not grow with the file. Missing propensities are NaN
(``BanditLog.feedback`` refuses them, ``usable`` drops them with a count), never invented.
"""

from __future__ import annotations

import re
import zipfile
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from caldec.models.errors import ModelInputError
from caldec.models.ope.estimators import LoggedFeedback
from caldec.models.ope.log_checks import first_problem
from caldec.models.types import FloatArray

LOG_FORMATS = ("dsjson", "obp", "obd")
MAX_ACTIONS = 100_000
CHUNK_ROUNDS = 5000
# what a reader may raise on a truncated or corrupt file: one line naming the file, never a
# traceback (pyarrow's errors are ValueError and OSError subclasses)
READ_ERRORS: tuple[type[BaseException], ...] = (
    TypeError, ValueError, KeyError, IndexError, OverflowError, RecursionError, MemoryError,
    OSError, EOFError, zipfile.BadZipFile, zlib.error, UnicodeError,
)  # fmt: skip


# the log's fields that log_checks.first_problem reads (all but the names)
_CHECKED = (
    "contexts", "actions", "rewards", "pscores", "n_actions", "positions", "eligible",
    "action_dist", "event_ids",
)  # fmt: skip


@dataclass(frozen=True)
class BanditLog:
    """Rounds of logged feedback. ``contexts`` is ``(n, d)`` (shared) or ``(n, K, d)``;
    ``pscores`` may hold NaN (unknown); ``action_dist`` is the logging policy's whole
    distribution where the log kept it (a row of NaN: not kept for that round); ``eligible``
    the action indices each round could choose from (``None``: all), ascending; ``positions``
    are 0-based slots (OBD has 3)."""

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
        return LoggedFeedback.of(
            self.actions, self.rewards, self.pscores, self.n_actions, self.action_dist
        )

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

    def check(self, place: Callable[[int], str] | None = None) -> BanditLog:
        """``self`` when every round passes ``log_checks.first_problem``; else a
        ``ModelInputError`` naming the first bad round (``place(i)``: its line or row)."""
        n = self.n
        if n == 0:
            raise ModelInputError("the log has no rounds")
        if (
            self.contexts.shape[0] != n
            or self.rewards.shape != (n,)
            or self.pscores.shape != (n,)
            or len(self.event_ids) != n
            or (self.positions is not None and self.positions.shape != (n,))
            or (self.eligible is not None and len(self.eligible) != n)
        ):
            raise ModelInputError("every round needs a context, an action, a reward and an id")
        problem = first_problem(**{name: getattr(self, name) for name in _CHECKED})
        if problem is not None:
            i, why = problem
            raise ModelInputError(f"{place(i) if place else f'round {i}'}: {why}")
        return self


@dataclass(frozen=True)
class LogShape:
    """What a scan of the whole file tells before any round is used: ``n_features`` columns
    per context row (per action when ``per_action``), ``n_actions`` actions, ``rounds``."""

    rounds: int
    n_actions: int
    n_features: int
    per_action: bool = False
    action_names: list[str] | None = None
    feature_names: list[str] | None = None


@dataclass(frozen=True)
class LogChunk:
    """Consecutive rounds of a file: ``log`` (checked), the index of its first round in the
    file, and each round's place there (``unit`` ``line`` or ``row``, ``numbers``)."""

    log: BanditLog
    start: int
    numbers: NDArray[np.int64]
    unit: str
    source: str

    def place(self, i: int) -> str:
        return f"{self.source} {self.unit} {int(self.numbers[i])}"


class LogStream(ABC):
    """A log file read in chunks; ``shape`` scans it once (cached)."""

    fmt: str = ""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._shape: LogShape | None = None

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def shape(self) -> LogShape:
        if self._shape is None:
            try:
                shape = self._scan()
            except ModelInputError:
                raise
            except READ_ERRORS as exc:
                raise self._unreadable(exc, None) from exc
            if shape.rounds == 0:
                raise ModelInputError(f"{self.name} holds no rounds")
            if shape.n_actions > MAX_ACTIONS:
                raise ModelInputError(
                    f"{self.name}: {shape.n_actions} actions; at most {MAX_ACTIONS} are supported"
                )
            self._shape = shape
        return self._shape

    def chunks(self, size: int = CHUNK_ROUNDS) -> Iterator[LogChunk]:
        """The rounds, ``size`` at a time, each chunk checked (the first bad round is a
        ``ModelInputError`` naming its line or row); a truncated or corrupt file is one too."""
        shape = self.shape
        done = 0
        try:
            for chunk in self._chunks(shape, size):
                chunk.log.check(chunk.place)
                done += chunk.log.n
                yield chunk
        except ModelInputError:
            raise
        except READ_ERRORS as exc:
            raise self._unreadable(exc, done) from exc
        if done != shape.rounds:
            raise ModelInputError(
                f"{self.name} changed while it was read ({shape.rounds} rounds, then {done})"
            )

    def read(self) -> BanditLog:
        """Every round as one checked ``BanditLog``."""
        return concat([chunk.log for chunk in self.chunks()], self.shape)

    def _unreadable(self, exc: BaseException, done: int | None) -> ModelInputError:
        where = "" if done is None else f" after {done} rounds"
        detail = str(exc).splitlines()[0][:200] if str(exc) else ""
        return ModelInputError(
            f"{self.name} is not a readable {self.fmt} log{where} ({type(exc).__name__}: {detail})"
        )

    @abstractmethod
    def _scan(self) -> LogShape: ...

    @abstractmethod
    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]: ...


class MemoryStream(LogStream):
    """A ``BanditLog`` already in memory, as chunks (``round i`` in messages)."""

    fmt = "in-memory"

    def __init__(self, log: BanditLog, source: str = "the log") -> None:
        super().__init__(Path(source))
        self.log = log
        self.source = source

    @property
    def name(self) -> str:
        return self.source

    def _scan(self) -> LogShape:
        log = self.log
        return LogShape(
            rounds=log.n,
            n_actions=log.n_actions,
            n_features=int(log.contexts.shape[-1]),
            per_action=log.contexts.ndim == 3,
            action_names=log.action_names,
            feature_names=log.feature_names,
        )

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        for start in range(0, self.log.n, size):
            rows = np.arange(start, min(start + size, self.log.n))
            yield LogChunk(self.log.subset(rows), start, rows, "round", self.source)


def concat(logs: list[BanditLog], shape: LogShape) -> BanditLog:
    """Chunks of one file as one ``BanditLog``."""
    if not logs:
        raise ModelInputError("the log has no rounds")
    first = logs[0]

    def joined(name: str) -> Any:
        parts = [getattr(log, name) for log in logs]
        if all(p is None for p in parts):
            return None
        if name == "action_dist":  # a chunk without it: its rounds' distributions not logged
            parts = [np.full((g.n, g.n_actions), np.nan) if p is None else p
                     for g, p in zip(logs, parts, strict=True)]  # fmt: skip
        elif name == "positions":
            parts = [np.zeros(g.n, np.int64) if p is None else p
                     for g, p in zip(logs, parts, strict=True)]  # fmt: skip
        return np.concatenate(parts)

    eligible = None
    if any(g.eligible is not None for g in logs):
        eligible = [e for g in logs for e in (g.eligible or [None] * g.n)]

    return replace(
        first,
        contexts=joined("contexts"),
        actions=joined("actions"),
        rewards=joined("rewards"),
        pscores=joined("pscores"),
        positions=joined("positions"),
        action_dist=joined("action_dist"),
        event_ids=[e for log in logs for e in log.event_ids],
        eligible=eligible,
        action_names=shape.action_names,
        feature_names=shape.feature_names,
    )


def id_stem(label: str) -> str:
    """``label`` (a file's name or stem) with every character an event id may not hold (the
    API's rule) replaced by ``_``: the ids of rounds a file names none for start with it."""
    return _NOT_ID.sub("_", label)[:100].strip(".") or "log"


def default_event_id(label: str, number: int) -> str:
    """The id of a round its file names none for: ``<id_stem(label)>:<line or row>``
    (dsjson: the file's stem, OBP: its name, OBD: its name up to the first dot, as before)."""
    return f"{id_stem(label)}:{number}"


_NOT_ID = re.compile(r"[^A-Za-z0-9_.:-]")


def open_log(path: Path, fmt: str) -> LogStream:
    """The log at ``path`` in ``fmt`` (``dsjson``, ``obp`` or ``obd``), not yet read."""
    if fmt not in LOG_FORMATS:
        raise ModelInputError(f"unknown log format {fmt!r} (one of {', '.join(LOG_FORMATS)})")
    if not path.is_file():
        raise ModelInputError(f"no log file at {path}")
    # (the readers import this module)
    from caldec.models.ope.dsjson import DsjsonStream
    from caldec.models.ope.obd import ObdStream
    from caldec.models.ope.obp import obp_stream

    if fmt == "dsjson":
        return DsjsonStream(path)
    if fmt == "obd":
        return ObdStream(path)
    return obp_stream(path)


def read_log(path: Path, fmt: str) -> BanditLog:
    """The whole log at ``path`` in ``fmt``, checked."""
    return open_log(path, fmt).read()


def read_dsjson(path: Path) -> BanditLog:
    """A dsjson file (``models.ope.dsjson``)."""
    return read_log(path, "dsjson")


def read_obp(path: Path) -> BanditLog:
    """OBP bandit feedback: ``.npz``, ``.parquet`` or JSON lines (``models.ope.obp``)."""
    return read_log(path, "obp")
