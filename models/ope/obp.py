"""Open Bandit Pipeline's bandit feedback as a ``LogStream``: ``.npz`` (the arrays of ``obp``'s
``bandit_feedback`` dict), ``.parquet`` (one row per round) or JSON lines (one object per round).

An ``.npz`` is read array by array straight from the archive, ``size`` rows at a time (the
``.npy`` header gives each array's shape, so nothing is loaded whole); a ``.parquet`` by row
batches; JSON lines line by line. Fields: ``action``, ``reward``, ``context`` (required),
``pscore``, ``position``, ``action_dist`` (``(n, K)`` or OBP's ``(n, K, positions)``: each
round keeps the distribution of its own position), ``eligible`` (index lists, or an ``(n, K)``
boolean mask), ``event_id``, ``n_actions``.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy

from caldec.models.errors import ModelInputError
from caldec.models.ope.dsjson import json_lines
from caldec.models.ope.log_checks import first_problem
from caldec.models.ope.logs import BanditLog, LogChunk, LogShape, LogStream, default_event_id

REQUIRED = ("action", "reward", "context")
PER_ROUND = ("action", "reward", "context", "pscore", "position", "action_dist", "eligible",
             "event_id")  # fmt: skip
# the dtypes each array of an .npz may have (numpy's kind codes), and how a message says them
KINDS = {"action": "iu", "reward": "iuf", "pscore": "iuf", "context": "iuf", "position": "iu",
         "action_dist": "iuf", "eligible": "iub", "event_id": "USiu"}  # fmt: skip
KINDS_SAY = {"action": "integer indices", "reward": "numbers", "pscore": "numbers",
             "context": "numbers", "position": "integer slots", "action_dist": "numbers",
             "eligible": "integer indices or a boolean mask",
             "event_id": "text or integers"}  # fmt: skip


def obp_stream(path: Path) -> LogStream:
    suffix = "".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix
    if suffix == ".npz":
        return NpzStream(path)
    if suffix == ".parquet":
        return ParquetStream(path)
    return ObpLinesStream(path)


def _chunk(
    arrays: dict[str, Any], shape: LogShape, path: Path, start: int, numbers: Any, unit: str
) -> LogChunk:
    """One chunk's columns as a ``LogChunk`` (contexts flattened to ``(n, -1)``)."""
    name = path.name
    actions = np.asarray(arrays["action"])
    if not np.issubdtype(actions.dtype, np.integer):
        raise ModelInputError(f"{name}: 'action' must hold integer indices")
    n = int(actions.shape[0])
    numbers = np.asarray(numbers, dtype=np.int64)
    context = np.asarray(arrays["context"], dtype=np.float64).reshape(n, -1)
    if context.shape[1] != shape.n_features:
        raise ModelInputError(
            f"{name} {unit} {numbers[0]}: 'context' has {context.shape[1]} values a round, "
            f"the file's first round {shape.n_features}"
        )
    pscore = arrays.get("pscore")
    pscores = np.full(n, np.nan) if pscore is None else np.asarray(pscore, dtype=np.float64)
    position = arrays.get("position")
    positions = None if position is None else np.asarray(position)
    if positions is not None and not np.issubdtype(positions.dtype, np.integer):
        raise ModelInputError(f"{name}: 'position' must hold integer slots")
    positions = None if positions is None else positions.astype(np.int64)
    dist = arrays.get("action_dist")
    dist = None if dist is None else np.asarray(dist, dtype=np.float64)
    actions = actions.astype(np.int64)
    if dist is not None and dist.ndim == 3:  # OBP: one distribution per position
        problem = first_problem(
            contexts=context, actions=actions, rewards=np.zeros(n), pscores=pscores,
            n_actions=shape.n_actions, positions=positions, action_dist=dist,
        )  # fmt: skip
        if problem is not None:
            raise ModelInputError(f"{name} {unit} {numbers[problem[0]]}: {problem[1]}")
        slot = np.zeros(n, dtype=np.int64) if positions is None else positions
        dist = dist[np.arange(n), :, slot]
    events = arrays.get("event_id")
    if events is None:
        event_ids: list[Any] = [default_event_id(name, int(i)) for i in numbers]
    else:
        event_ids = [_event_id(e) for e in events]
    return LogChunk(
        BanditLog(
            contexts=context,
            actions=actions,
            rewards=np.asarray(arrays["reward"], dtype=np.float64),
            pscores=pscores,
            n_actions=shape.n_actions,
            event_ids=event_ids,
            positions=positions,
            action_dist=dist,
            eligible=_eligible(arrays.get("eligible"), shape.n_actions),
        ),
        start,
        numbers,
        unit,
        name,
    )


def _event_id(value: Any) -> Any:
    """Text as it is, integers as their digits; anything else stays as it is (and the checks
    refuse it: ``None`` is not an event id)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_):
        return str(int(value))
    if isinstance(value, np.str_):
        return str(value)
    return value


def _eligible(value: Any, n_actions: int) -> list[list[int] | None] | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.dtype == np.bool_:
        if value.ndim != 2 or value.shape[1] != n_actions:
            raise ModelInputError(f"an 'eligible' mask must be (rounds, {n_actions})")
        return [np.flatnonzero(row).tolist() for row in value]
    if isinstance(value, np.ndarray) and value.ndim == 2:
        if not np.issubdtype(value.dtype, np.integer):
            raise ModelInputError("'eligible' must hold action indices")
        return [row.tolist() for row in value]  # kept as listed: the checks refuse bad ones
    out: list[list[int] | None] = []
    for row in value:
        if row is None:
            out.append(None)
        elif isinstance(row, list | tuple | np.ndarray):
            out.append(list(row))
        else:
            raise ModelInputError("'eligible' must hold a list of action indices per round")
    return out


# -- .npz -----------------------------------------------------------------------------------


def _header(handle: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype[Any]]:
    version = npy.read_magic(handle)
    if version == (1, 0):
        shape, fortran, dtype = npy.read_array_header_1_0(handle)
    elif version == (2, 0):
        shape, fortran, dtype = npy.read_array_header_2_0(handle)
    else:
        raise ModelInputError(f"unsupported .npy format version {version}")
    return tuple(int(s) for s in shape), bool(fortran), np.dtype(dtype)


class NpzStream(LogStream):
    fmt = "obp"

    def _members(self, archive: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
        infos = archive.infolist()
        return {i.filename[:-4]: i for i in infos if i.filename.endswith(".npy")}

    def _scan(self) -> LogShape:
        name = self.name
        with zipfile.ZipFile(self.path) as archive:
            members = self._members(archive)
            missing = [k for k in REQUIRED if k not in members]
            if missing:
                raise ModelInputError(f"{name}: OBP feedback needs {', '.join(missing)}")
            headers = {}
            for key, info in members.items():
                with archive.open(info) as handle:
                    headers[key] = _header(handle)
            for key, (_, _, dtype) in headers.items():
                if dtype.hasobject:
                    raise ModelInputError(f"{name}: '{key}' holds Python objects (pickles refused)")
                kinds = KINDS.get(key)
                if kinds is not None and dtype.kind not in kinds:
                    raise ModelInputError(
                        f"{name}: '{key}' has dtype {dtype}, not {KINDS_SAY[key]}"
                    )
            action_shape, _, action_dtype = headers["action"]
            if len(action_shape) != 1 or not np.issubdtype(action_dtype, np.integer):
                raise ModelInputError(f"{name}: 'action' must be a 1-D array of integer indices")
            n = action_shape[0]
            for key in PER_ROUND:
                if key in headers and (not headers[key][0] or headers[key][0][0] != n):
                    raise ModelInputError(
                        f"{name}: '{key}' has shape {headers[key][0]}, 'action' has {n} rows"
                    )
            if "n_rounds" in members and int(self._scalar(archive, members["n_rounds"])) != n:
                raise ModelInputError(f"{name}: 'n_rounds' does not match the {n} rows of 'action'")
            if "n_actions" in members:
                n_actions = int(self._scalar(archive, members["n_actions"]))
            elif "action_dist" in headers and len(headers["action_dist"][0]) >= 2:
                n_actions = headers["action_dist"][0][1]
            else:
                n_actions = 1 + max(
                    (int(block.max()) for block in self._rows(archive, members["action"], 50_000)),
                    default=-1,
                )
        width = int(np.prod(headers["context"][0][1:], dtype=np.int64))
        return LogShape(rounds=n, n_actions=n_actions, n_features=width)

    def _scalar(self, archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> Any:
        with archive.open(info) as handle:
            value = npy.read_array(handle, allow_pickle=False)
        if value.shape != ():
            raise ModelInputError(f"{self.name}: '{info.filename[:-4]}' must be a single number")
        return value[()]

    def _rows(self, archive: zipfile.ZipFile, info: zipfile.ZipInfo, size: int) -> Iterator[Any]:
        """``size`` rows at a time of one member (C order read in place; a Fortran-order
        array, which no writer of bandit feedback makes, is read whole)."""
        key = info.filename[:-4]
        with archive.open(info) as handle:
            shape, fortran, dtype = _header(handle)
            n = shape[0]
            if fortran and len(shape) > 1:
                whole = np.frombuffer(handle.read(), dtype=dtype)
                if whole.size != int(np.prod(shape)):
                    raise ModelInputError(f"{self.name}: '{key}' is truncated")
                array = whole.reshape(shape[::-1]).T
                for start in range(0, n, size):
                    yield array[start : start + size]
                return
            row = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
            for start in range(0, n, size):
                count = min(size, n - start)
                data = handle.read(row * count)
                if len(data) != row * count:
                    raise ModelInputError(
                        f"{self.name}: '{key}' is truncated (row {start + len(data) // max(row, 1)}"
                        f" of {n})"
                    )
                yield np.frombuffer(data, dtype=dtype).reshape((count, *shape[1:]))

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        with zipfile.ZipFile(self.path) as archive:
            members = self._members(archive)
            keys = [k for k in PER_ROUND if k in members]
            readers = [self._rows(archive, members[k], size) for k in keys]
            start = 0
            for blocks in zip(*readers, strict=True):
                arrays = dict(zip(keys, blocks, strict=True))
                count = int(blocks[0].shape[0])
                rows = np.arange(start, start + count)
                yield _chunk(arrays, shape, self.path, start, rows, "row")
                start += count


# -- .parquet and JSON lines ----------------------------------------------------------------


def _columns(table: dict[str, list[Any]], name: str, numbers: Any, unit: str) -> dict[str, Any]:
    """A chunk's rows as OBP columns: a missing ``pscore`` is NaN, a missing ``action_dist`` a
    row of NaN (not logged), ``eligible`` lists as they are."""
    out: dict[str, Any] = {}
    for key, values in table.items():
        if key not in PER_ROUND:
            continue
        if key == "eligible":
            if any(v is not None for v in values):
                out[key] = values
            continue
        if key == "event_id":
            out[key] = [_event_id(v) for v in values]
            continue
        if key == "pscore":
            values = [np.nan if v is None else v for v in values]
        elif key == "action_dist":
            width = next((len(v) for v in values if v is not None), 0)
            values = [[np.nan] * width if v is None else v for v in values]
        for i, v in enumerate(values):
            if v is None or isinstance(v, str | bool | dict):
                raise ModelInputError(f"{name} {unit} {numbers[i]}: {key!r} must be numeric")
        try:
            out[key] = np.array(values, dtype=np.int64 if key in ("action", "position") else None)
        except (ValueError, TypeError, OverflowError) as exc:
            raise ModelInputError(
                f"{name}: column {key!r} is ragged or not numeric near {unit} {numbers[0]}"
            ) from exc
        if out[key].dtype.kind not in "iuf":
            raise ModelInputError(f"{name}: column {key!r} is not numeric near {unit} {numbers[0]}")
    return out


class _Widths:
    """What the scan of row-wise OBP files learns: the largest action, each list's length."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.rounds = 0
        self.max_action = -1
        self.context: int | None = None
        self.dist: int | None = None
        self.n_actions: int | None = None

    def add(self, row: dict[str, Any], where: str) -> None:
        for key in REQUIRED:
            if row.get(key) is None:
                raise ModelInputError(f"{where}: no {key!r}")
        self.rounds += 1
        action = row["action"]
        if isinstance(action, bool) or not isinstance(action, int):
            raise ModelInputError(f"{where}: 'action' must be an integer index")
        self.max_action = max(self.max_action, action)
        context = row["context"]
        width = len(context) if isinstance(context, list) else 1
        if self.context is None:
            self.context = width
        elif width != self.context:
            raise ModelInputError(
                f"{where}: 'context' has {width} values, the first round {self.context}"
            )
        dist = row.get("action_dist")
        if isinstance(dist, list):
            if self.dist is None:
                self.dist = len(dist)
            elif len(dist) != self.dist:
                raise ModelInputError(
                    f"{where}: 'action_dist' has {len(dist)} values, an earlier round {self.dist}"
                )
        if row.get("n_actions") is not None and self.n_actions is None:
            self.n_actions = int(row["n_actions"])

    def shape(self) -> LogShape:
        n_actions = self.n_actions or self.dist or self.max_action + 1
        return LogShape(rounds=self.rounds, n_actions=n_actions, n_features=self.context or 0)


class ObpLinesStream(LogStream):
    fmt = "obp"

    def _scan(self) -> LogShape:
        widths = _Widths(self.name)
        for number, line in json_lines(self.path):
            widths.add(line, f"{self.name} line {number}")
        return widths.shape()

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        records: dict[str, list[Any]] = {}
        numbers: list[int] = []
        start = 0

        def flush() -> LogChunk:
            arrays = _columns(records, self.name, numbers, "line")
            return _chunk(arrays, shape, self.path, start, numbers, "line")

        for number, line in json_lines(self.path):
            for key in PER_ROUND:
                if key in line or key in records:
                    records.setdefault(key, [None] * len(numbers)).append(line.get(key))
            numbers.append(number)
            if len(numbers) == size:
                yield flush()
                start += len(numbers)
                records, numbers = {}, []
        if numbers:
            yield flush()


class ParquetStream(LogStream):
    fmt = "obp"

    def _scan(self) -> LogShape:
        import pyarrow.parquet as pq

        table = pq.ParquetFile(self.path)
        have = set(table.schema_arrow.names)
        missing = [k for k in REQUIRED if k not in have]
        if missing:
            raise ModelInputError(f"{self.name}: OBP feedback needs {', '.join(missing)}")
        widths = _Widths(self.name)
        columns = [k for k in (*REQUIRED, "action_dist", "n_actions") if k in have]
        row = 0
        for batch in table.iter_batches(batch_size=20_000, columns=columns):
            data = batch.to_pydict()
            for i in range(batch.num_rows):
                widths.add({k: data[k][i] for k in columns}, f"{self.name} row {row}")
                row += 1
        return widths.shape()

    def _chunks(self, shape: LogShape, size: int) -> Iterator[LogChunk]:
        import pyarrow.parquet as pq

        table = pq.ParquetFile(self.path)
        columns = [k for k in table.schema_arrow.names if k in PER_ROUND]
        start = 0
        for batch in table.iter_batches(batch_size=size, columns=columns):
            numbers = np.arange(start, start + batch.num_rows)
            arrays = _columns(batch.to_pydict(), self.name, numbers, "row")
            yield _chunk(arrays, shape, self.path, start, numbers, "row")
            start += batch.num_rows
