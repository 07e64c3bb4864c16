"""A policy's log written to OBP's array files (``caldec export --out x.npz|x.parquet``), with
flat memory: rows are read page by page (``export.rounds``) and written block by block.

``.npz``: each array goes to its own ``.npy`` file as its blocks arrive (the header first, sized
by a count of the rows taken before), then the files are zipped into the ``.npz`` from disk.
``.parquet``: row groups of ``BLOCK`` rounds through pyarrow's writer.
"""

from __future__ import annotations

import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits import export
from caldec.service.core.errors import InvalidInput

BLOCK = 5000


@dataclass(frozen=True)
class LogRange:
    """A policy's rewarded rounds logged between ``since`` and ``until`` (None: open), read
    page by page as OBP records."""

    factory: sessionmaker[Session]
    shape: export.PolicyShape
    since: datetime | None = None
    until: datetime | None = None

    def records(self) -> Iterator[dict[str, Any]]:
        rounds = export.rounds(
            self.factory, self.shape.policy_id, self.since, self.until, self.shape.page_rows
        )
        for round_ in rounds:
            yield export.obp_record(round_, self.shape)

    def count(self) -> int:
        return export.count_rounds(self.factory, self.shape.policy_id, self.since, self.until)


class _NpyStream:
    """One array of known shape written to a ``.npy`` file block by block."""

    def __init__(self, path: Path, shape: tuple[int, ...], dtype: Any) -> None:
        self.path = path
        self.dtype = np.dtype(dtype)
        self.shape = shape
        self.handle: IO[bytes] = path.open("wb")
        npy.write_array_header_1_0(
            self.handle,
            {
                "descr": npy.dtype_to_descr(self.dtype),
                "fortran_order": False,
                "shape": shape,
            },  # fmt: skip
        )
        self.rows = 0

    def write(self, block: Any) -> None:
        array = np.asarray(block, dtype=self.dtype)
        if array.shape[1:] != self.shape[1:]:
            raise InvalidInput(f"rows of {self.path.stem} changed shape mid-log: {array.shape}")
        self.handle.write(np.ascontiguousarray(array).tobytes())
        self.rows += array.shape[0]

    def close(self) -> None:
        self.handle.close()


def write_npz(log: LogRange, out: Path) -> int:
    """OBP's bandit-feedback arrays as ``.npz``; the number of rounds written."""
    n = log.count()
    if n == 0:
        raise InvalidInput(f"policy {log.shape.name!r} has no rewarded rounds in this range")
    k = len(log.shape.arms)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        folder = Path(tmp)
        streams: dict[str, _NpyStream] = {}
        batch: list[dict[str, Any]] = []
        taken = 0

        def flush() -> None:
            if not streams:
                width = len(batch[0]["context"])
                for name, dims, dtype in (
                    ("action", (n,), np.int64), ("reward", (n,), np.float64),
                    ("pscore", (n,), np.float64), ("position", (n,), np.int64),
                    ("context", (n, width), np.float64), ("action_dist", (n, k), np.float64),
                ):  # fmt: skip
                    streams[name] = _NpyStream(folder / f"{name}.npy", dims, dtype)
            streams["action"].write([r["action"] for r in batch])
            streams["reward"].write([r["reward"] for r in batch])
            streams["pscore"].write([np.nan if r["pscore"] is None else r["pscore"] for r in batch])
            streams["position"].write(np.zeros(len(batch), dtype=np.int64))
            streams["context"].write([r["context"] for r in batch])
            streams["action_dist"].write(
                [[np.nan] * k if r["action_dist"] is None else r["action_dist"] for r in batch]
            )
            batch.clear()

        for record in log.records():
            if taken == n:
                break  # rounds logged since the count: the next export has them
            batch.append(record)
            taken += 1
            if len(batch) == BLOCK:
                flush()
        if batch:
            flush()
        for stream in streams.values():
            stream.close()
        if taken != n:  # fewer rows than counted (quarantined meanwhile): the headers are wrong
            raise InvalidInput("the log changed while it was exported; run the export again")
        for name, value in (("n_rounds", n), ("n_actions", k)):
            np.save(folder / f"{name}.npy", np.int64(value))
        with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
            for path in sorted(folder.glob("*.npy")):
                archive.write(path, path.name)  # streamed from disk
    return n


def write_parquet(log: LogRange, out: Path) -> int:
    """OBP's fields as a ``.parquet`` table, one row per round, in row groups of ``BLOCK``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [
            ("event_id", pa.string()),
            ("timestamp", pa.string()),
            ("action", pa.int64()),
            ("reward", pa.float64()),
            ("pscore", pa.float64()),
            ("position", pa.int64()),
            ("context", pa.list_(pa.float64())),
            ("action_dist", pa.list_(pa.float64())),
            ("eligible", pa.list_(pa.int64())),
        ]
    )
    n = 0
    batch: list[dict[str, Any]] = []
    with pq.ParquetWriter(out, schema) as writer:
        for record in log.records():
            batch.append(record)
            if len(batch) == BLOCK:
                writer.write_table(pa.Table.from_pylist(batch, schema=schema))
                n += len(batch)
                batch = []
        if batch:
            writer.write_table(pa.Table.from_pylist(batch, schema=schema))
            n += len(batch)
    if n == 0:
        out.unlink(missing_ok=True)
        raise InvalidInput(f"policy {log.shape.name!r} has no rewarded rounds in this range")
    return n
