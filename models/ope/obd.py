"""The Open Bandit Dataset's CSV files (Saito et al., 2021; ZOZOTOWN, CC BY 4.0) as a
``LogStream``: read by pandas in chunks, once to learn the categories of the one-hot columns
(and the positions and items), then again chunk by chunk."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.ope.logs import BanditLog, LogChunk, LogShape, LogStream, id_stem

NEED = ("item_id", "position", "click", "propensity_score")
SCAN_ROWS = 50_000


class ObdStream(LogStream):
    """An Open Bandit Dataset CSV (``item_id, position, click, propensity_score``,
    ``user_feature_*`` hashed categories, ``user-item_affinity_*``): the context is the
    one-hot user features, the affinities and the one-hot position (1-3 become 0-2)."""

    fmt = "obd"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._user: dict[str, list[str]] = {}  # column -> its categories, sorted
        self._affinity: list[str] = []
        self._low = 0  # the smallest position (becomes 0)
        self._slots: list[int] = []  # the positions seen, 0-based, sorted

    def _frames(self, size: int) -> Iterator[Any]:
        import pandas as pd

        with pd.read_csv(self.path, chunksize=size) as reader:
            yield from reader

    def _numbers(self, frame: Any, column: str, integer: bool) -> Any:
        """A column as numbers; the first that is not one is a one-line error."""
        import pandas as pd

        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if integer:
            bad |= values != np.round(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ModelInputError(
                f"{self.name} line {int(frame.index[i]) + 2}: {column} "
                f"{frame[column].iloc[i]!r} is not {'an integer' if integer else 'a number'}"
            )
        return values.astype(np.int64) if integer else values

    def _scan(self) -> LogShape:
        rounds, max_item = 0, -1
        low: int | None = None
        seen_positions: set[int] = set()
        categories: dict[str, set[str]] = {}
        for frame in self._frames(SCAN_ROWS):
            missing = [c for c in NEED if c not in frame.columns]
            if missing:
                raise ModelInputError(f"{self.name}: an OBD file needs {', '.join(sorted(NEED))}")
            if not categories and not self._affinity:
                self._affinity = [c for c in frame.columns if c.startswith("user-item_affinity_")]
                categories = {c: set() for c in frame.columns if c.startswith("user_feature_")}
            for column, values in categories.items():
                values.update(frame[column].astype(str).unique().tolist())
            self._numbers(frame, "click", integer=False)
            self._numbers(frame, "propensity_score", integer=False)
            for column in self._affinity:
                self._numbers(frame, column, integer=False)
            items = self._numbers(frame, "item_id", integer=True)
            positions = self._numbers(frame, "position", integer=True)
            max_item = max(max_item, int(items.max()))
            seen_positions.update(np.unique(positions).tolist())
            low = int(positions.min()) if low is None else min(low, int(positions.min()))
            rounds += len(frame)
        self._low = low or 0
        self._slots = sorted(p - self._low for p in seen_positions)
        self._user = {c: sorted(v) for c, v in categories.items()}
        names = [f"{c}_{v}" for c, values in self._user.items() for v in values]
        names += [*self._affinity, *(f"position_{p}" for p in self._slots)]
        return LogShape(
            rounds=rounds, n_actions=max_item + 1, n_features=len(names), feature_names=names
        )

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        start = 0
        for frame in self._frames(size):
            n = len(frame)
            parts = []
            for column, values in self._user.items():
                index = {v: j for j, v in enumerate(values)}
                codes = np.array([index.get(v, -1) for v in frame[column].astype(str)])
                if (codes < 0).any():
                    raise ModelInputError(f"{self.name} changed while it was read ({column})")
                onehot = np.zeros((n, len(values)))
                onehot[np.arange(n), codes] = 1.0
                parts.append(onehot)
            parts.append(frame[self._affinity].to_numpy(dtype=np.float64).reshape(n, -1))
            position = self._numbers(frame, "position", integer=True) - self._low
            slot = {p: j for j, p in enumerate(self._slots)}
            slots = np.zeros((n, len(self._slots)))
            slots[np.arange(n), [slot[int(p)] for p in position]] = 1.0
            parts.append(slots)
            stem = id_stem(self.name.split(".")[0])
            index = frame["Unnamed: 0"] if "Unnamed: 0" in frame.columns else frame.index
            lines = np.asarray(frame.index, dtype=np.int64) + 2  # the header is line 1
            yield LogChunk(
                BanditLog(
                    contexts=np.concatenate(parts, axis=1),
                    actions=self._numbers(frame, "item_id", integer=True),
                    rewards=self._numbers(frame, "click", integer=False),
                    pscores=self._numbers(frame, "propensity_score", integer=False),
                    n_actions=shape.n_actions,
                    event_ids=[f"{stem}:{i}" for i in index],
                    positions=position,
                    feature_names=shape.feature_names,
                ),
                start,
                lines,
                "line",
                self.name,
            )
            start += n


def read_obd(path: Path) -> BanditLog:
    """An Open Bandit Dataset CSV as one ``BanditLog`` (``ObdStream``)."""
    from caldec.models.ope.logs import read_log

    return read_log(path, "obd")
