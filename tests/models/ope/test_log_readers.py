"""The log readers (no database): any chunk size reads the same log, the formats agree on
the same rounds, and the checks name the first bad round."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from caldec.models.errors import ModelInputError
from caldec.models.ope.log_checks import first_problem
from caldec.models.ope.logs import BanditLog, MemoryStream, concat, open_log, read_log

N = 37


def _arrays(n: int = N, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    dist = rng.dirichlet(np.ones(3), size=n)
    action = np.array([rng.choice(3, p=p) for p in dist])
    return {
        "event_id": np.array([f"e{i}" for i in range(n)]),
        "action": action,
        "reward": rng.normal(size=n),
        "pscore": dist[np.arange(n), action],
        "context": rng.normal(size=(n, 4)),
        "action_dist": dist,
        "n_actions": np.int64(3),
    }


def records_of(arrays: dict[str, Any]) -> list[dict[str, Any]]:
    """OBP bandit-feedback arrays as the JSON lines ``caldec import`` reads, one per round."""
    n = len(arrays["action"])
    return [
        {
            "event_id": str(arrays["event_id"][i]),
            "action": int(arrays["action"][i]),
            "reward": float(arrays["reward"][i]),
            "pscore": float(arrays["pscore"][i]),
            "context": arrays["context"][i].tolist(),
            "action_dist": arrays["action_dist"][i].tolist(),
        }
        for i in range(n)
    ]


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = _arrays()
    np.savez(tmp_path / "log.npz", **arrays)
    np.savez_compressed(tmp_path / "zipped.npz", **arrays)
    records = records_of(arrays)
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    pq.write_table(pa.Table.from_pylist(records), tmp_path / "log.parquet")
    return {p.name: p for p in tmp_path.iterdir()}


def _same(a: BanditLog, b: BanditLog) -> None:
    assert a.n == b.n and a.n_actions == b.n_actions and a.event_ids == b.event_ids
    for field in ("contexts", "actions", "rewards", "pscores", "action_dist"):
        x, y = getattr(a, field), getattr(b, field)
        assert (x is None and y is None) or np.allclose(x, y, equal_nan=True), field


@pytest.mark.parametrize("size", [1, 5, 36, 37, 5000])
def test_every_chunk_size_reads_the_same_log(files: dict[str, Path], size: int) -> None:
    whole = read_log(files["log.npz"], "obp")
    for name in files:
        stream = open_log(files[name], "obp")
        chunks = list(stream.chunks(size))
        assert [c.start for c in chunks] == list(range(0, N, size))
        _same(concat([c.log for c in chunks], stream.shape), whole)


def test_dsjson_reads_in_chunks_as_a_whole(tmp_path: Path) -> None:
    arrays = _arrays()
    lines = []
    for i in range(N):
        chosen = int(arrays["action"][i])
        ids = [chosen + 1, *(j + 1 for j in range(3) if j != chosen)]
        lines.append({
            "_label_cost": -float(arrays["reward"][i]),
            "_label_probability": float(arrays["pscore"][i]),
            "_label_Action": chosen + 1,
            "EventId": str(arrays["event_id"][i]),
            "a": ids if i % 4 else ids[:2],  # some rounds with an eligible subset
            "c": {"x": {f"f{j}": float(arrays["context"][i, j]) for j in range(4)}},
        })  # fmt: skip
    path = tmp_path / "log.jsonl"
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    stream = open_log(path, "dsjson")
    assert (stream.shape.rounds, stream.shape.n_actions, stream.shape.n_features) == (N, 3, 4)
    whole = stream.read()
    pieces = concat([c.log for c in stream.chunks(3)], stream.shape)
    _same(pieces, whole)
    assert pieces.eligible == whole.eligible and whole.eligible is not None
    assert whole.eligible[1] == sorted(j - 1 for j in lines[1]["a"])
    assert np.allclose(whole.contexts, arrays["context"])


@given(st.integers(1, 40), st.integers(0, N - 1))
def test_the_first_bad_round_is_named_whatever_the_chunks(size: int, bad: int) -> None:
    arrays = _arrays()
    arrays["pscore"] = arrays["pscore"].copy()
    arrays["pscore"][bad] = 1.5
    log = BanditLog(
        contexts=arrays["context"], actions=arrays["action"].astype(np.int64),
        rewards=arrays["reward"], pscores=arrays["pscore"], n_actions=3,
        event_ids=[str(e) for e in arrays["event_id"]], action_dist=arrays["action_dist"],
    )  # fmt: skip
    with pytest.raises(ModelInputError, match=rf"^the log round {bad}: the logged propensity 1.5"):
        for _ in MemoryStream(log).chunks(size):
            pass


def test_first_problem_reports_the_earliest_round_over_all_checks() -> None:
    arrays = _arrays(10)
    dist = arrays["action_dist"].copy()
    dist[6] = [0.5, 0.5, 0.5]
    actions = arrays["action"].astype(np.int64)
    actions[8] = 3
    problem = first_problem(
        contexts=arrays["context"], actions=actions, rewards=arrays["reward"],
        pscores=arrays["pscore"], n_actions=3, action_dist=dist,
        eligible=[None] * 4 + [[0, 1, 2, 2]] + [None] * 5,
    )  # fmt: skip
    assert problem == (4, "the eligible set lists action 2 twice")
    assert first_problem(
        contexts=arrays["context"], actions=arrays["action"], rewards=arrays["reward"],
        pscores=arrays["pscore"], n_actions=3, action_dist=arrays["action_dist"],
    ) is None  # fmt: skip
